"""Benchmark of the inspector: viser frame push rate, predict latency, retraining, concurrent browsers.

Run by hand (not a test)::

    python3 benchmarks/bench_server.py                      # synthetic problem, no session
    python3 benchmarks/bench_server.py --session DIR        # also retrain on DIR's cached features
                                                            # and open the viser view in the 8 browsers

Targets (issue 5): frames of 50k points pushed to the viser view at >= 10 frames/s; predict p95
<= 20 ms for one vector and <= 100 ms for 1000; retraining a depth-2 model from cached features
<= 2 s; 8 browser clients at once without errors. Each figure is printed with a baseline measured
in the same run (the same work without the service around it) and their ratio.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import statistics
import threading
import time

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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

    from app.viewer.probe import ViserTestClient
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
    from app.state import TrainSpec
    from rainfall_core.model import MixtureOfExperts, default_thresholds

    problem = state.problem(settings)
    spec = TrainSpec(depth=2, thresholds=tuple(default_thresholds(2)), settings=settings)
    full, bare = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state.train(spec, activate=False)
        full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        MixtureOfExperts(depth=2, thresholds=list(spec.thresholds)).fit(problem.X_train, problem.y_train)
        bare.append(time.perf_counter() - t0)
    return statistics.median(full), statistics.median(bare), len(problem.y_train)


# ---- 4. concurrent browsers ------------------------------------------------------------------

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
            pg.on("pageerror", lambda exc, i=i: errors.append(f"page {i}: {exc}"))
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", help="session directory: retrain on its features, embed its viser view")
    ap.add_argument("--skip-browsers", action="store_true")
    args = ap.parse_args()

    import uvicorn

    from app.server import create_app
    from app.state import DatasetSettings, InspectorState, TrainSpec
    from rainfall_core.model import default_thresholds

    import os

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
    state.train(TrainSpec(depth=2, thresholds=tuple(default_thresholds(2)), settings=synth), activate=True)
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
        full, bare, n = bench_retrain(state, synth)
        print(f"  synthetic, {n} windows: {full:5.2f} s (target <= 2)   bare fit {bare:5.2f} s   ratio {full / bare:.2f}")
        if sessions:
            settings = state.default_settings(state.session_ids[0])
            t0 = time.perf_counter()
            state.problem(settings)
            print(f"  session features built once in {time.perf_counter() - t0:.1f} s (then cached)")
            full, bare, n = bench_retrain(state, settings)
            print(f"  session, {n} windows: {full:5.2f} s (target <= 2)   bare fit {bare:5.2f} s   ratio {full / bare:.2f}")

        if not args.skip_browsers:
            print("== 8 browser clients at once (page" + (" + embedded viser view" if viewer else "") + ")")
            ready, n, secs, errors = bench_browsers(f"http://127.0.0.1:{port}/",
                                                    f"http://127.0.0.1:{viewer.port}/" if viewer else None)
            _, _, one_secs, _ = bench_browsers(f"http://127.0.0.1:{port}/",
                                               f"http://127.0.0.1:{viewer.port}/" if viewer else None, n=1)
            print(f"  {ready}/{n} ready in {secs:.1f} s, {len(errors)} errors   baseline 1 client {one_secs:.1f} s"
                  f"   ratio {secs / one_secs:.1f}")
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
