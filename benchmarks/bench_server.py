"""Benchmark of the inspector: viser frame push rate, predict latency, retraining, concurrent browsers,
and the server under a mixed load.

Run by hand (not a test)::

    python3 benchmarks/bench_server.py                      # synthetic problem, no session
    python3 benchmarks/bench_server.py --session DIR        # also retrain on DIR's cached features
                                                            # and open the viser view in the 8 browsers
    python3 benchmarks/bench_server.py --load DIR           # only the mixed load (issue 15), below
    python3 benchmarks/bench_server.py --load DIR --busy-cores 1 --baseline-code /tmp/old   # issue 22

Mixed load (issue 15), loopback only, bounded in count and time: the inspector of session DIR
runs in its own process as ``rainfall serve`` runs it (``serve_state``: its own API socket, views
playing, builds isolated), from this checkout or from ``--baseline-code`` (another checkout, run
first: before and after in the same run); this process sends ~50 req/s for ``--load-seconds``
(frames, filter, predict, config, models; open loop, at most ``rate x seconds`` requests) while 8
viewers connect, watch a few seconds and disconnect again and again (in a process of their own, as
browsers are: their decoding must not delay the clocks of the request threads), a feature build for a new
crop box (``--new-crop``) is requested at 5 s, and ``--busy-cores`` other processes each hold a
core (a busy host). Reported: 20 sequential keep-alive requests to /api/health on the quiet
server (the regression check of issue 22: a median of 20 ms or more means the accepted
connections have Nagle's algorithm on again and wait ~40 ms for delayed ACKs), errors, API
p50/p95 (and the same requests one by one before the load, as the baseline), the build's time,
the server's RSS before, at the peak, after the viewers left; the load average. Exit 1 on errors
or a failed keep-alive check.

Targets (issue 5): frames of 50k points pushed to the viser view at >= 10 frames/s; predict p95
<= 20 ms for one vector and <= 100 ms for 1000; retraining a depth-2 model from cached features
<= 2 s; 8 browser clients at once without errors. Each figure is printed with a baseline measured
in the same run (the same work without the service around it) and their ratio.
"""

from __future__ import annotations

import sys
from pathlib import Path

# The headless viser client and the loopback helpers live with the tests (tests/viser_probe.py, helpers.py).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import argparse
import functools
import os
import shutil
import statistics
import threading
import time
from typing import Any

import numpy as np
from helpers import free_port  # the tests' loopback helpers


def p95(values: list[float]) -> float:
    return float(np.percentile(values, 95))


def synthetic_problem(n_train: int = 1000, n_val: int = 200, seed: int = 3):
    """Windows like the paper's: 8 features (mean/std of count, intensity, range, MST), 0-60 mm/h."""
    from rainfall_core.problem import make_problem

    rng = np.random.default_rng(seed)

    def windows(n: int):
        y = rng.uniform(0.5, 60.0, n)
        count = 30 * y ** 0.8 + rng.normal(0, 15, n)
        X = np.column_stack([count, 0.2 * np.sqrt(np.abs(count)) + rng.normal(0, 0.5, n),
                             12 - 0.05 * y + rng.normal(0, 0.5, n), rng.normal(1, 0.2, n),
                             3 + 0.02 * y + rng.normal(0, 0.3, n), rng.normal(1.5, 0.2, n),
                             0.9 + 0.002 * y + rng.normal(0, 0.02, n), rng.normal(0.05, 0.01, n)])
        return X, y

    names = ["mean_count", "std_count", "mean_intensity", "std_intensity", "mean_range", "std_range",
             "mean_mst", "std_mst"]
    (Xt, yt), (Xv, yv) = windows(n_train), windows(n_val)
    return make_problem(Xt, yt, Xv, yv, names)


# ---- 1. viser push ---------------------------------------------------------------------------

def bench_viser_push(n_points: int, n_frames: int = 40) -> float:
    """Frames/s of ``n_points``-point clouds (positions + intensity colours, the viewer's path),
    counted when a connected client has received them."""
    import viser
    from viser_probe import ViserTestClient  # tests/viser_probe.py

    from app.viewer.scene import intensity_colors

    rng = np.random.default_rng(0)
    frames = []
    for _ in range(8):
        pts = np.empty(n_points, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
        for f in ("x", "y"):
            pts[f] = rng.uniform(-5, 5, n_points)
        pts["z"] = rng.uniform(-1, 4, n_points)
        pts["intensity"] = rng.uniform(0, 40, n_points)
        frames.append(pts)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        handle = server.scene.add_point_cloud("/noise", np.zeros((1, 3), np.float32), colors=(255, 0, 0),
                                              point_size=0.05, precision="float32")
        client = ViserTestClient(server.get_port())
        client.wait_for(lambda m: m.get("type") == "PointCloudMessage")

        def received() -> int:
            with client._lock:
                return sum(1 for m in client.messages if m.get("name") == "/noise" and "points" in m.get("updates", {}))

        t0 = time.perf_counter()
        for i in range(n_frames):
            pts = frames[i % len(frames)]
            xyz = np.column_stack([pts["x"], pts["y"], pts["z"]])
            with server.atomic():
                handle.points = xyz
                handle.colors = intensity_colors(pts["intensity"])
            # Like the playback loop: the next frame is not pushed before the previous one left.
            deadline = time.perf_counter() + 5
            while received() < i + 1 and time.perf_counter() < deadline:
                time.sleep(0.0005)
        elapsed = time.perf_counter() - t0
        got = received()
        client.close()
        return got / elapsed
    finally:
        server.stop()


# ---- 2. predict latency ----------------------------------------------------------------------

def bench_predict(state, port: int) -> dict[str, float]:
    import httpx

    from app.state import DatasetSettings

    X = state.problem(DatasetSettings(None)).X_train
    one = {"features": X[:1].tolist()}
    many = {"features": np.tile(X, (2, 1))[:1000].tolist()}
    model = state.model().model
    out: dict[str, float] = {}
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
        for _ in range(5):
            c.post("/api/predict", json=one)
        for name, body, reps in (("one", one, 200), ("1000", many, 40)):
            t_api, t_direct = [], []
            Xb = np.asarray(body["features"])
            for _ in range(reps):
                t0 = time.perf_counter()
                r = c.post("/api/predict", json=body)
                t_api.append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
                t0 = time.perf_counter()
                model.posterior(Xb)
                t_direct.append(time.perf_counter() - t0)
            out[f"api_{name}_p95_ms"] = 1e3 * p95(t_api)
            out[f"direct_{name}_p95_ms"] = 1e3 * p95(t_direct)
    return out


# ---- 3. retraining ---------------------------------------------------------------------------

def bench_retrain(state, settings, repeats: int = 3) -> tuple[float, float, int]:
    """Seconds to retrain depth 2 from cached features (state.train: fit + evaluate + register),
    and the bare fit as the baseline."""
    from rainfall_core.model import ModelConfig

    problem = state.problem(settings)
    config = ModelConfig()
    full, bare = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state.train(config, settings, activate=False)
        full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        config.build().fit(problem.X_train, problem.y_train)
        bare.append(time.perf_counter() - t0)
    return statistics.median(full), statistics.median(bare), len(problem.y_train)


# ---- 4. concurrent browsers ------------------------------------------------------------------

def _note_page_error(errors: list[str], i: int, exc: Exception) -> None:
    errors.append(f"page {i}: {exc}")


def bench_browsers(url: str, viser_url: str | None, n: int = 8) -> tuple[int, int, float, list[str]]:
    """Open ``n`` pages at once (each its own browser context), wait until each is ready.
    Returns (ready pages, n, seconds, errors)."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    ready = 0
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=shutil.which("chromium") or "/usr/bin/chromium",
                              args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                                    "--disable-component-update", "--disable-sync", "--no-first-run"])
        pages = []
        t0 = time.perf_counter()
        for i in range(n):
            ctx = b.new_context(viewport={"width": 1200, "height": 900})
            pg = ctx.new_page()
            pg.on("pageerror", functools.partial(_note_page_error, errors, i))
            pg.goto(url, wait_until="commit")
            pages.append(pg)
        for i, pg in enumerate(pages):
            try:
                pg.wait_for_selector("body[data-ready='1']", timeout=120_000)
                pg.wait_for_function("document.querySelector('#kept').textContent !== '–'", timeout=120_000)
                if viser_url:
                    pg.frame_locator("#viewer").locator("canvas").first.wait_for(timeout=120_000)
                ready += 1
            except Exception as exc:  # noqa: BLE001 - counted and reported
                errors.append(f"page {i}: {type(exc).__name__}: {str(exc).splitlines()[0]}")
        elapsed = time.perf_counter() - t0
        b.close()
    return ready, n, elapsed, errors


# ---- 5. mixed load (issue 15, busy host: issue 22) -------------------------------------------

#: The server process of the load benchmark, run from the checkout under test (PYTHONPATH): the
#: state, viewer and app served by ``serve_state`` as ``rainfall serve`` does (its own API socket,
#: builds isolated), the views playing so that the viewers get frames.
SERVE_SNIPPET = """
import functools, inspect, sys
import app.viewer as viewer
from app.commands.serve import prepare_state, serve_state
state, _ = prepare_state(sys.argv[1], progress=False)
kw = dict(host="127.0.0.1", port=int(sys.argv[2]), viser_port=int(sys.argv[3]))
if "viewer_options" in inspect.signature(serve_state).parameters:  # the views in their own process
    kw["viewer_options"] = {"start_playing": True}
else:  # older checkouts (--baseline-code): the viewer in this process
    viewer.InspectorViewer = functools.partial(viewer.InspectorViewer, start_playing=True)
sys.exit(serve_state(state, **kw))
"""


def _rss_mib(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in open(f"/proc/{pid}/task/{pid}/children").read().split()]
    except OSError:
        return []


def _spin(stop) -> None:
    """Another program holding one core (a busy host)."""
    while not stop.is_set():
        for _ in range(100_000):
            pass


def _viewers(vport: int, n_viewers: int, stop, results) -> None:
    """In a process of its own: ``n_viewers`` viewers connect, watch 2-6 s and disconnect again
    and again until ``stop``; puts (connections, seconds watched, clouds received meanwhile,
    errors) on ``results``."""
    from viser_probe import ViserTestClient  # tests/viser_probe.py

    connections = [0]
    watched = [0.0, 0]  # viewer-seconds watched, clouds received meanwhile
    errors: list[str] = []
    lock = threading.Lock()

    def viewer_loop(k: int) -> None:
        vr = np.random.default_rng(100 + k)
        while not stop.is_set():
            try:
                v = ViserTestClient(vport)
                v.send_camera()  # as a browser does: viser registers the client, the viewer sends its clouds
                v.wait_for(lambda m: m.get("type") == "PointCloudMessage", timeout_s=30)
                start, t_watch = v.count(), time.perf_counter()
                stop.wait(float(vr.uniform(2.0, 6.0)))  # watching the playback
                with v._lock:  # the clouds it got meanwhile: the views keep playing under the load
                    clouds = sum(1 for m in v.messages[start:] if m.get("name") == "/noise"
                                 and "points" in m.get("updates", {}))
                with lock:
                    connections[0] += 1
                    watched[0] += time.perf_counter() - t_watch
                    watched[1] += clouds
                v.close()
            except Exception as exc:  # noqa: BLE001 - counted and reported
                with lock:
                    errors.append(f"viewer {k}: {type(exc).__name__}: {exc}")
                stop.wait(1.0)

    threads = [threading.Thread(target=viewer_loop, args=(k,), daemon=True) for k in range(n_viewers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(45)
    results.put((connections[0], watched[0], watched[1], errors))


def keepalive_ms(base_url: str, n: int = 20) -> list[float]:
    """Milliseconds of ``n`` sequential requests to /api/health on one keep-alive connection."""
    import httpx

    out = []
    with httpx.Client(base_url=base_url, timeout=30) as c:
        c.get("/api/health")  # the connection is open from here on
        for _ in range(n):
            t0 = time.perf_counter()
            assert c.get("/api/health").status_code == 200
            out.append(1e3 * (time.perf_counter() - t0))
    return out


#: A keep-alive request slower than this (median) means Nagle's algorithm is back on the accepted
#: connections: each response then waits for the client's delayed ACK, ~40 ms on Linux.
KEEPALIVE_REGRESSION_MS = 20.0


def bench_load(session_dir: str, *, code_dir: str, seconds: float, rate: float, n_viewers: int, new_crop: float,
               busy_cores: int) -> dict:
    """One mixed-load run against a server from ``code_dir``; returns its figures (printed too)."""
    import multiprocessing as mp
    import subprocess
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    import httpx

    port, vport = free_port(), free_port()
    cache = tempfile.mkdtemp(prefix="bench-load-cache-")  # every run builds its new crop box cold
    log = tempfile.NamedTemporaryFile(prefix="bench-load-server-", suffix=".log", delete=False)
    env = dict(os.environ, PYTHONPATH=code_dir, LIDAR_RAINFALL_CACHE=cache)
    t_start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", SERVE_SNIPPET, session_dir, str(port), str(vport)], cwd=code_dir,
                            env=env, stdout=subprocess.DEVNULL, stderr=log)
    base_url = f"http://127.0.0.1:{port}"
    ctx = mp.get_context("spawn")
    stop_busy = ctx.Event()
    busy = [ctx.Process(target=_spin, args=(stop_busy,), daemon=True) for _ in range(busy_cores)]
    figures: dict = {"code": code_dir, "errors": None}
    try:
        with httpx.Client(base_url=base_url, timeout=30) as c:
            deadline = time.perf_counter() + 600
            while True:
                try:
                    if c.get("/api/health").status_code == 200:
                        break
                except httpx.HTTPError:
                    if proc.poll() is not None or time.perf_counter() > deadline:
                        print(f"  server did not start (see {log.name})")
                        return figures
                    time.sleep(0.2)
            sid = c.get("/api/config").json()["session_ids"][0]
            rec = c.get(f"/api/sessions/{sid}").json()["recordings"][0]["name"]
            frames_url = f"/api/sessions/{sid}/recordings/{rec}/frames"
            while (r := c.get(frames_url)).status_code == 202:
                time.sleep(1)
            n_frames = r.json()["count"]
            n_feat = len(c.get("/api/models/active").json()["feature_names"])
            while (r := c.get(f"/api/sessions/{sid}/recordings/{rec}/features")).status_code == 202:
                time.sleep(1)  # built in the server's worker (this run's cache is empty)
            X = r.json()["X"]
        print(f"  server ({code_dir}) up in {time.perf_counter() - t_start:.1f} s: session {sid}, recording {rec}, "
              f"{n_frames} frames, {len(X)} windows of {n_feat} features")
        ka = keepalive_ms(base_url)
        figures["keepalive_median_ms"], figures["keepalive_max_ms"] = statistics.median(ka), max(ka)
        verdict = "ok" if figures["keepalive_median_ms"] < KEEPALIVE_REGRESSION_MS else "REGRESSION (Nagle on?)"
        print(f"  20 sequential keep-alive /api/health (quiet): median {statistics.median(ka):.1f} ms, max "
              f"{max(ka):.1f} ms   regression check (median < {KEEPALIVE_REGRESSION_MS:g} ms): {verdict}")
        rng = np.random.default_rng(0)

        def request_spec(i: int):
            kind = ("frame", "frame", "filter", "predict1", "predict100", "config", "models", "frame")[i % 8]
            if kind == "frame":
                return kind, "GET", f"{frames_url}/{int(rng.integers(n_frames))}", None
            if kind == "filter":
                return kind, "GET", f"/api/models/active/filter?cutoff={rng.uniform(0.05, 0.9):.3f}", None
            if kind == "predict1":
                return kind, "POST", "/api/predict", {"features": [X[int(rng.integers(len(X)))]], "grid_points": 200}
            if kind == "predict100":
                rows = [X[int(j)] for j in rng.integers(len(X), size=100)]
                return kind, "POST", "/api/predict", {"features": rows}
            return kind, "GET", "/api/config" if kind == "config" else "/api/models", None

        local = threading.local()

        def send(spec) -> tuple[str, float, int | str]:
            kind, method, url, body = spec
            if not hasattr(local, "client"):
                local.client = httpx.Client(base_url=base_url, timeout=30)
            t0 = time.perf_counter()
            try:
                r = local.client.request(method, url, json=body)
                status: int | str = r.status_code
            except httpx.HTTPError as exc:
                status = type(exc).__name__
            return kind, time.perf_counter() - t0, status

        # Baseline: the same requests one after the other on the quiet server (no viewers, no build).
        with ThreadPoolExecutor(max_workers=1) as pool:
            baseline = list(pool.map(send, [request_spec(i) for i in range(200)]))
        base_ms = [1e3 * d for _, d, st in baseline if st == 200]
        rss_before = _rss_mib(proc.pid)
        figures["baseline_p50_ms"], figures["baseline_p95_ms"] = np.percentile(base_ms, 50), np.percentile(base_ms, 95)
        print(f"  baseline (sequential, quiet): p50 {figures['baseline_p50_ms']:.1f} ms, p95 "
              f"{figures['baseline_p95_ms']:.1f} ms; server RSS {rss_before:.0f} MiB")

        for b in busy:
            b.start()
        stop = threading.Event()
        # The viewers in a process of their own, as browsers are: their decoding must not delay
        # this process's request threads (whose clocks measure the API).
        stop_viewers = ctx.Event()
        viewer_results = ctx.Queue()
        viewers_proc = ctx.Process(target=_viewers, args=(vport, n_viewers, stop_viewers, viewer_results), daemon=True)
        viewers_proc.start()

        build: dict[str, Any] = {"status": None, "seconds": None, "polls": 0}

        def build_loop() -> None:
            stop.wait(5.0)
            url = f"/api/sessions/{sid}/recordings/{rec}/features?crop_size_m={new_crop:g}"
            t0 = time.perf_counter()
            with httpx.Client(base_url=base_url, timeout=60) as bc:
                while time.perf_counter() - t0 < seconds + 120:
                    r = bc.get(url)
                    build["polls"] += 1
                    if r.status_code != 202:
                        build["status"], build["seconds"] = r.status_code, time.perf_counter() - t0
                        return
                    time.sleep(float(r.headers.get("Retry-After", 2)))
            build["status"] = "unfinished"

        rss_peak = [rss_before]

        def rss_loop() -> None:
            while not stop.is_set():
                rss_peak[0] = max(rss_peak[0], _rss_mib(proc.pid))
                stop.wait(0.5)

        builder = threading.Thread(target=build_loop, daemon=True)
        watcher = threading.Thread(target=rss_loop, daemon=True)
        for t in (builder, watcher):
            t.start()
        n_total = int(rate * seconds)
        futures = []
        load_avg_during = []
        t0 = time.perf_counter()
        with ThreadPoolExecutor(max_workers=32) as pool:
            for i in range(n_total):  # open loop: request i is sent at i / rate
                delay = t0 + i / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                futures.append(pool.submit(send, request_spec(i)))
                if i % int(rate * 10) == 0:
                    load_avg_during.append(os.getloadavg()[0])
            results = [f.result() for f in futures]
        elapsed = time.perf_counter() - t0
        stop.set()
        stop_viewers.set()
        try:
            n_conn, watched_s, clouds, viewer_errors = viewer_results.get(timeout=60)
        except Exception:  # noqa: BLE001 - the viewers' process did not report: counted as its error
            n_conn, watched_s, clouds, viewer_errors = 0, 0.0, 0, ["the viewers' process did not report"]
        viewers_proc.join(15)
        cloud_rate = clouds / watched_s if watched_s else 0.0
        time.sleep(5.0)  # viewers gone: let the server release
        rss_after = _rss_mib(proc.pid)
        builder.join(timeout=seconds + 130)
        stop_busy.set()
        ok = [1e3 * d for _, d, st in results if st == 200]
        errors = [(k, st) for k, _, st in results if st != 200]
        figures.update(errors=len(errors), requests=len(results), rate=len(results) / elapsed,
                       p50_ms=np.percentile(ok, 50), p95_ms=np.percentile(ok, 95), p99_ms=np.percentile(ok, 99),
                       max_ms=max(ok), viewer_errors=len(viewer_errors), build_s=build["seconds"],
                       clouds_per_s=cloud_rate,
                       load=load_avg_during)
        print(f"  {len(results)} requests in {elapsed:.1f} s ({len(results) / elapsed:.1f} req/s sent), "
              f"{n_viewers} viewers: {n_conn} connections, {len(viewer_errors)} viewer errors, "
              f"{cloud_rate:.1f} clouds/s received per watching viewer; "
              f"{busy_cores} other process(es) spinning on a core each")
        print(f"  API: {len(errors)} errors; p50 {figures['p50_ms']:.1f} ms, p95 {figures['p95_ms']:.1f} ms, "
              f"p99 {figures['p99_ms']:.1f} ms, max {max(ok):.0f} ms   (target p95 <= 100 ms; baseline p95 "
              f"{figures['baseline_p95_ms']:.1f} ms, ratio {figures['p95_ms'] / figures['baseline_p95_ms']:.1f})")
        for kind in ("frame", "filter", "predict1", "predict100", "config", "models"):
            d = [1e3 * x for k, x, st in results if k == kind and st == 200]
            if d:
                print(f"    {kind:10s} n={len(d):4d}  p50 {np.percentile(d, 50):7.1f} ms  "
                      f"p95 {np.percentile(d, 95):7.1f} ms")
        for e in sorted(set(errors))[:8]:
            print("    error:", e)
        for e in viewer_errors[:5]:
            print("    ", e)
        build_s = f"{build['seconds']:.1f} s" if build["seconds"] is not None else "-"
        print(f"  feature build for crop {new_crop:g} m: {build['status']} after {build_s} ({build['polls']} polls, "
              "202 until done)")
        workers = ", ".join(f"{_rss_mib(p):.0f}" for p in _children(proc.pid)) or "none"
        print(f"  server RSS: before {rss_before:.0f} MiB, peak {rss_peak[0]:.0f} MiB, after the viewers left "
              f"{rss_after:.0f} MiB ({100 * (rss_after - rss_before) / rss_before:+.1f} %); "
              f"child processes: {workers} MiB")
        print(f"  load average during the load: {', '.join(f'{x:.1f}' for x in load_avg_during)}")
        return figures
    finally:
        stop_busy.set()
        for b in busy:
            if b.is_alive():
                b.join(5)
            if b.is_alive():
                b.kill()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()
        shutil.rmtree(cache, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", help="session directory: retrain on its features, embed its viser view")
    ap.add_argument("--skip-browsers", action="store_true")
    ap.add_argument("--load", metavar="DIR", help="only the mixed-load benchmark on session DIR")
    ap.add_argument("--load-seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=50.0, help="API requests per second of the load")
    ap.add_argument("--viewers", type=int, default=8)
    ap.add_argument("--new-crop", type=float, default=14.5,
                    help="crop box (m) whose features are built during the load")
    ap.add_argument("--busy-cores", type=int, default=0,
                    help="processes spinning on a core each during the load (a busy host; 1 on this 2-core machine)")
    ap.add_argument("--baseline-code", metavar="DIR", default=None,
                    help="also run the load against a server from this checkout first (e.g. an older commit in a "
                         "git worktree): before and after in the same run")
    ap.add_argument("--baseline-session", metavar="DIR", default=None,
                    help="the session the --baseline-code server serves (default: the --load one); for an older "
                         "checkout that refuses today's manifest keys: a copy of the session (bags linked) whose "
                         "session.toml leaves them out (give it as --load too to serve the same to both)")
    args = ap.parse_args()
    if args.load:
        print(f"load average at start: {os.getloadavg()[0]:.1f} ({os.cpu_count()} CPUs)")
        print(f"== mixed load: {args.rate:g} req/s for {args.load_seconds:g} s, {args.viewers} viewers, "
              f"a feature build for a {args.new_crop:g} m crop box, {args.busy_cores} busy core(s)")
        here = str(Path(__file__).resolve().parents[1])
        runs = {}
        for label, code_dir in ((("before", args.baseline_code),) if args.baseline_code else ()) + (("now", here),):
            print(f"-- {label}: server from {code_dir}")
            session = args.baseline_session if label == "before" and args.baseline_session else args.load
            runs[label] = bench_load(session, code_dir=code_dir, seconds=min(args.load_seconds, 300.0),
                                     rate=min(args.rate, 200.0), n_viewers=min(args.viewers, 16),
                                     new_crop=args.new_crop, busy_cores=min(args.busy_cores, 4))
        if len(runs) == 2 and all(r.get("errors") is not None for r in runs.values()):
            b, n = runs["before"], runs["now"]
            print("-- before -> now: keep-alive median {:.1f} -> {:.1f} ms; load p50 {:.1f} -> {:.1f} ms, "
                  "p95 {:.1f} -> {:.1f} ms, errors {} -> {}".format(
                      b["keepalive_median_ms"], n["keepalive_median_ms"], b["p50_ms"], n["p50_ms"], b["p95_ms"],
                      n["p95_ms"], b["errors"], n["errors"]))
        print(f"load average at the end: {os.getloadavg()[0]:.1f}")
        now = runs["now"]
        ok = now.get("errors") == 0 and now.get("keepalive_median_ms", 1e9) < KEEPALIVE_REGRESSION_MS
        return 0 if ok else 1

    import uvicorn

    from app.server import create_app
    from app.state import DatasetSettings, InspectorState
    from rainfall_core.model import ModelConfig

    # Figures on a shared 2-core machine move with its load: print it with them.
    print(f"load average at start: {os.getloadavg()[0]:.1f} ({os.cpu_count()} CPUs)")
    print("== viser push (frames/s received by a connected client)")
    base = bench_viser_push(5_000)
    rate = bench_viser_push(50_000)
    print(f"  50k points: {rate:6.1f} frames/s   (target >= 10)   baseline 5k points: {base:6.1f} frames/s"
          f"   ratio {rate / base:.2f}")

    sessions = []
    if args.session:
        from rainfall_core.io.session import load_session

        sessions = [load_session(args.session)]
    state = InspectorState(sessions, problem=synthetic_problem())
    synth = DatasetSettings(None)
    state.train(ModelConfig(), synth, activate=True)
    viewer = None
    if sessions:
        from app.viewer import InspectorViewer

        viewer = InspectorViewer(state, port=free_port())
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(state, viser_port=viewer.port if viewer else None),
                                           host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    try:
        print("== predict over HTTP (loopback uvicorn), p95")
        r = bench_predict(state, port)
        print(f"  1 vector:     {r['api_one_p95_ms']:7.2f} ms (target <= 20)    direct posterior "
              f"{r['direct_one_p95_ms']:6.2f} ms   ratio {r['api_one_p95_ms'] / r['direct_one_p95_ms']:.1f}")
        print(f"  1000 vectors: {r['api_1000_p95_ms']:7.2f} ms (target <= 100)   direct posterior "
              f"{r['direct_1000_p95_ms']:6.2f} ms   ratio {r['api_1000_p95_ms'] / r['direct_1000_p95_ms']:.1f}")

        print("== retrain depth 2 from cached features (fit + evaluation + registration), median of 3")
        full, bare, n_windows = bench_retrain(state, synth)
        print(f"  synthetic, {n_windows} windows: {full:5.2f} s (target <= 2)   bare fit {bare:5.2f} s   "
              f"ratio {full / bare:.2f}")
        if sessions:
            settings = state.default_settings(state.session_ids[0])
            t0 = time.perf_counter()
            state.problem(settings)
            print(f"  session features built once in {time.perf_counter() - t0:.1f} s (then cached)")
            full, bare, n_windows = bench_retrain(state, settings)
            print(f"  session, {n_windows} windows: {full:5.2f} s (target <= 2)   bare fit {bare:5.2f} s   "
                  f"ratio {full / bare:.2f}")

        if not args.skip_browsers:
            print("== 8 browser clients at once (page" + (" + embedded viser view" if viewer else "") + ")")
            ready, n_pages, secs, errors = bench_browsers(f"http://127.0.0.1:{port}/",
                                                    f"http://127.0.0.1:{viewer.port}/" if viewer else None)
            _, _, one_secs, _ = bench_browsers(f"http://127.0.0.1:{port}/",
                                               f"http://127.0.0.1:{viewer.port}/" if viewer else None, n=1)
            print(f"  {ready}/{n_pages} ready in {secs:.1f} s, {len(errors)} errors   baseline 1 client "
                  f"{one_secs:.1f} s   ratio {secs / one_secs:.1f}")
            for e in errors[:8]:
                print("   ", e)
            health = __import__("httpx").get(f"http://127.0.0.1:{port}/api/health").json()
            print(f"  server afterwards: {health['status']}")
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        if viewer:
            viewer.stop()
        state.close()
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
