"""Benchmarks of the feature pipeline (run by hand: ``python3 benchmarks/bench_features.py``).

Every ratio is against a baseline measured in the same run:

1. Exact EMST on real frames (the rain clouds of the demo and primary sessions in the 10 m box),
   by size class, against *today's code*: the EMST of the baseline commit (``--baseline``,
   default the last commit before the compiled EMST), loaded from git into a module of its own.
   The two must give the same length on every frame.
2. The same on clustered synthetic frames (density falling off with range, as rain seen by a
   lidar) and on uniform ones, by size.
3. Against the dense MST (scipy's csgraph MST on the dense distance matrix) at every size from 2
   to 2,500 points and at the kernel switch (``DENSE_MAX``; beyond, the dense matrix only grows
   worse): the exact EMST must never be slower.
3b. The two compiled kernels (dense Prim and kd-tree Boruvka) side by side on the same clouds
   from 1,000 to 5,000 points, real and synthetic (``crossover``): where ``DENSE_MAX`` belongs.
4. All-in features (read, decode, crop, features) of every frame of the primary session's rain
   cloud on one core: ms per frame and x real time at the session's frame rate; the same with
   the baseline EMST on a part of it.
5. One recording split into time chunks: 1 and 2 worker processes (identical tables; the load
   average is printed, the machine may be shared).
6. Frames skipped when only a problem file is requested (outside the ground truth's kept ranges).
7. A crop-box change in the inspector: retraining on the demo session at a new crop size.

Sessions: ``--demo DIR --primary DIR`` (made with ``rainfall simulate``); missing ones are
simulated into ``--work`` (the primary with 120 s segments unless ``--primary`` is given).
Prints figures and ratios; no pass/fail. ``--quick`` for fewer frames and repeats.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.spatial.distance import cdist

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rainfall_core.features import (  # noqa: E402
    emst_length,
    mst,  # noqa: E402
)
from rainfall_core.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2  # noqa: E402
from rainfall_core.io.rostypes import ros2_typestore  # noqa: E402
from rainfall_core.preprocess import CropBox, crop  # noqa: E402

BOX = CropBox(10.0)
#: The last commit before the compiled EMST: "today's code" of issue 14.
BASELINE_REF = "3b18cad"
SIZE_CLASSES = ((2, 150), (150, 300), (300, 600), (600, 1200), (1200, 2500), (2500, 5000))


def best_of(fn, *, repeats: int, number: int) -> float:
    """Smallest mean time (s) of ``number`` calls over ``repeats`` batches."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def load_baseline(ref: str):
    """The EMST module of commit ``ref`` (git show), importable beside today's."""
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:rainfall_core/features/mst.py"],
                          check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="bench-baseline-")) / "baseline_mst.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("baseline_mst", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import the baseline EMST module written to {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def csgraph_dense(points: np.ndarray) -> float:
    """scipy's MST on the dense distance matrix."""
    return float(minimum_spanning_tree(cdist(points, points)).sum())


def load_avg() -> str:
    return " / ".join(f"{v:.2f}" for v in os.getloadavg())


# ---------------------------------------------------------------------------------- sessions

def ensure_sessions(args) -> dict[str, Path]:
    from rainfall_core.io.session import is_session_dir

    work = Path(args.work)
    out = {}
    for name, given, extra in (("demo", args.demo, []), ("primary", args.primary, ["--segment-duration", "120"])):
        path = Path(given) if given else work / f"{name}-session"
        if not is_session_dir(path):
            print(f"  simulating the {name} session into {path} ...", flush=True)
            subprocess.run([sys.executable, "-m", "app.cli", "simulate", str(ROOT / f"sample_configs/sim_{name}.toml"),
                            "--out", str(path), "--quiet", *extra], check=True, cwd=ROOT)
        out[name] = path
    return out


def real_frames(session_dir: Path, target: int) -> tuple[list[np.ndarray], int]:
    """(P, 3) rain points in the 10 m box of every k-th frame of each recording (about
    ``target`` frames in all) and k."""
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.bags import iter_clouds, topic_message_count
    from rainfall_core.pipeline.sources import source_topic

    cfg = DatasetConfig.load(session_dir, crop_size_m=BOX.size_m)
    topic = source_topic(cfg.session, cfg.noise)
    total = sum(topic_message_count(rec.bag, topic) for rec in cfg.session.recordings)
    every = max(1, total // target)
    out = []
    for rec in cfg.session.recordings:
        for k, f in enumerate(iter_clouds(rec.bag, topic, bounds=BOX.bounds)):
            if k % every == 0:
                out.append(np.stack([f.points["x"], f.points["y"], f.points["z"]], axis=1).astype(np.float64))
    return out, every


def clustered(rng: np.random.Generator, n: int) -> np.ndarray:
    """Rain-like cloud: density falling with range (most points within a few m), inside the box."""
    pts = np.empty((0, 3))
    while len(pts) < n:
        r = 0.8 + rng.exponential(2.0, 2 * n)
        d = rng.normal(size=(2 * n, 3))
        d /= np.linalg.norm(d, axis=1)[:, None]
        p = d * r[:, None]
        pts = np.concatenate([pts, p[BOX.mask(p)]])
    return pts[:n]


# ---------------------------------------------------------------------------------- EMST

def time_frames(fn, frames: list[np.ndarray], repeats: int) -> float:
    """Best total time (s) of ``fn`` over all ``frames``."""
    return time_side_by_side([fn], frames, repeats)[0]


def time_side_by_side(fns, frames: list[np.ndarray], repeats: int) -> list[float]:
    """Best total time (s) of each of ``fns`` over all ``frames``, the functions taking turns
    within every repeat (so that a load change on the shared machine hits them alike)."""
    for fn in fns:
        for f in frames[:3]:
            fn(f)
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            for f in frames:
                fn(f)
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def bench_emst_classes(label: str, frames: list[np.ndarray], baseline, previous, repeats: int) -> None:
    print(f"== exact EMST on {label}: {len(frames)} frames, today's code vs the compiled EMST"
          + (" (and the previous compiled EMST)" if previous else ""))
    sizes = np.array([len(f) for f in frames])
    for lo, hi in SIZE_CLASSES:
        sel = [f for f, n in zip(frames, sizes) if lo <= n < hi]
        if not sel:
            continue
        for f in sel[:: max(1, len(sel) // 20)]:
            a, b = emst_length(f), baseline.emst_length(f)
            assert abs(a - b) <= 1e-9 * max(a, 1e-12), (len(f), a, b)
        fns = [emst_length, baseline.emst_length] + ([previous.emst_length] if previous else [])
        t_new, t_old, *t_prev = time_side_by_side(fns, sel, repeats)
        med = int(np.median([len(f) for f in sel]))
        prev = (f" | previous {t_prev[0] / len(sel) * 1e3:7.3f} ms (x{t_prev[0] / t_new:4.1f})" if t_prev else "")
        print(f"  {lo:5d}-{hi - 1:<5d} points: {len(sel):4d} frames (median {med:5d}): "
              f"new {t_new / len(sel) * 1e3:7.3f} ms | today {t_old / len(sel) * 1e3:7.3f} ms per frame "
              f"(x{t_old / t_new:5.1f}){prev}")


def bench_emst_synthetic(rng: np.random.Generator, baseline, previous, quick: bool) -> None:
    print("== exact EMST on synthetic frames (clustered: rain-like range fall-off; uniform in the box)")
    for kind in ("clustered", "uniform"):
        for n in (150, 300, 600, 1000, 1500, 2500, 4000):
            clouds = [clustered(rng, n) if kind == "clustered" else rng.uniform(BOX.lower, BOX.upper, (n, 3))
                      for _ in range(3 if quick else 6)]
            for c in clouds[:2]:
                assert abs(emst_length(c) - baseline.emst_length(c)) <= 1e-9 * emst_length(c)
            fns = [emst_length, baseline.emst_length] + ([previous.emst_length] if previous else [])
            t_new, t_old, *t_prev = (t / len(clouds) for t in time_side_by_side(fns, clouds, 3))
            prev = f" | previous {t_prev[0] * 1e3:7.3f} ms (x{t_prev[0] / t_new:4.1f})" if t_prev else ""
            print(f"  {kind:9s} n={n:5d}: new {t_new * 1e3:7.3f} ms | today {t_old * 1e3:7.3f} ms "
                  f"(x{t_old / t_new:5.1f}){prev}")


def bench_dense(rng: np.random.Generator, baseline, quick: bool) -> None:
    print("== exact EMST vs the dense MST (scipy csgraph on the dense distance matrix), clustered points")
    print(f"   (dense Prim kernel up to {mst.DENSE_MAX} points, kd-tree Boruvka above)")
    worst = float("inf")
    for n in (2, 3, 5, 10, 20, 50, 100, 150, 200, 300, 500, 800, 1000, 1400, 2000, 2500, mst.DENSE_MAX,
              mst.DENSE_MAX + 1):
        pts = clustered(rng, n)
        assert abs(emst_length(pts) - csgraph_dense(pts)) <= 1e-9 * max(csgraph_dense(pts), 1e-12)
        number = max(1, int((2e4 if quick else 1e5) / (n * n) * 50)) if n > 100 else (200 if quick else 1000)
        t_new = best_of(lambda pts=pts: emst_length(pts), repeats=5, number=number)
        t_dense = best_of(lambda pts=pts: csgraph_dense(pts), repeats=3, number=max(1, number // 4))
        t_old = best_of(lambda pts=pts: baseline.emst_length(pts), repeats=3, number=max(1, number // 4))
        worst = min(worst, t_dense / t_new)
        print(f"  n={n:5d}: new {t_new * 1e3:8.3f} ms | dense {t_dense * 1e3:8.3f} ms (x{t_dense / t_new:6.1f}) | "
              f"today {t_old * 1e3:8.3f} ms (today vs dense x{t_dense / t_old:5.2f})")
    print(f"  smallest dense/new ratio over all sizes: x{worst:.1f}")


def bench_crossover(rng: np.random.Generator, real: list[np.ndarray], quick: bool) -> None:
    """Dense Prim against kd-tree Boruvka on the same clouds, by size (both exact: equal lengths)."""
    print(f"== the two EMST kernels side by side (DENSE_MAX = {mst.DENSE_MAX}: Prim up to it, Boruvka above)")

    def prim(p: np.ndarray) -> float:
        return float(np.sqrt(mst._prim(p)[2]).sum())

    def boruvka(p: np.ndarray) -> float:
        return float(np.sqrt(mst._boruvka(p, mst._LEAF_SIZE, mst._K_NEAR)[2]).sum())

    def compare(label: str, clouds: list[np.ndarray]) -> None:
        clouds = [np.ascontiguousarray(c, dtype=np.float64) for c in clouds]
        for c in clouds[:2]:
            assert abs(prim(c) - boruvka(c)) <= 1e-9 * prim(c)
        t_p, t_b = (t / len(clouds) for t in time_side_by_side([prim, boruvka], clouds, 3))
        print(f"  {label}: Prim {t_p * 1e3:7.3f} ms | Boruvka {t_b * 1e3:7.3f} ms (Boruvka / Prim x{t_b / t_p:4.2f})")

    sizes = np.array([len(f) for f in real])
    per_bin = 8 if quick else 25
    for lo, hi in ((1000, 1500), (1500, 2000), (2000, 2500), (2500, 3000), (3000, 3500), (3500, 4000),
                   (4000, 5000)):
        sel = [f for f, n in zip(real, sizes) if lo <= n < hi]
        if sel:
            sel = sel[:: max(1, len(sel) // per_bin)]
            compare(f"real {lo:4d}-{hi - 1:<4d} points, {len(sel):3d} frames", sel)
    for kind in ("clustered", "uniform"):
        for n in (1000, 2000, 3000, 3500, 4000, 5000):
            clouds = [clustered(rng, n) if kind == "clustered" else rng.uniform(BOX.lower, BOX.upper, (n, 3))
                      for _ in range(3 if quick else 6)]
            compare(f"{kind:9s} n={n:5d}", clouds)


# ---------------------------------------------------------------------------------- pipeline

def bench_all_in(primary: Path, baseline, quick: bool) -> None:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.features import frame as frame_module
    from rainfall_core.pipeline import featurize_chunk

    cfg = DatasetConfig.load(primary, cache=False)
    rate = cfg.session.frame_rate_hz
    print(f"== all-in features (read, decode, crop {BOX.size_m:g} m, {', '.join(cfg.frame_features)}) of every "
          f"frame of {primary.name}, one core; load {load_avg()}")
    total_frames, total_s = 0, 0.0
    for rec in cfg.session.recordings:
        t0 = time.perf_counter()
        out = featurize_chunk(cfg.session, rec.name, cfg)
        dt = time.perf_counter() - t0
        n = len(out["t_s"])
        total_frames += n
        total_s += dt
        print(f"  {rec.name}: {n} frames (median {int(np.median(out['n_points']))} points) in {dt:.1f} s: "
              f"{dt / n * 1e3:.2f} ms per frame, x{1 / rate / (dt / n):.0f} real time at {rate:g} Hz")
    per_new = total_s / total_frames
    print(f"  all: {per_new * 1e3:.2f} ms per frame, x{1 / rate / per_new:.0f} real time")
    # Today's code on the first part of a recording (all of it would take minutes).
    rec = cfg.session.recordings[0]
    a, _ = _span(rec.bag)
    stop = a + (60.0 if quick else 180.0)
    saved = frame_module.emst_length
    t0 = time.perf_counter()
    new_part = featurize_chunk(cfg.session, rec.name, cfg, None, stop)
    t_new = time.perf_counter() - t0
    frame_module.emst_length = baseline.emst_length
    try:
        t0 = time.perf_counter()
        old_part = featurize_chunk(cfg.session, rec.name, cfg, None, stop)
        t_old = time.perf_counter() - t0
    finally:
        frame_module.emst_length = saved
    np.testing.assert_allclose(old_part["values"], new_part["values"], rtol=1e-9)
    n = len(new_part["t_s"])
    print(f"  first {stop - a:.0f} s of {rec.name} ({n} frames): new {t_new / n * 1e3:.2f} ms per frame "
          f"(x{1 / rate / (t_new / n):.0f} real time) | today's EMST {t_old / n * 1e3:.2f} ms per frame "
          f"(x{1 / rate / (t_old / n):.0f} real time): x{t_old / t_new:.1f}")


def _span(bag: Path) -> tuple[float, float]:
    from rainfall_core.io.bags import bag_time_span_s

    return bag_time_span_s(bag)


def _burn(n: int) -> float:
    """A pure-CPU loop; returns its wall time (s)."""
    t0, x = time.perf_counter(), 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - t0


def available_parallelism(n: int = 20_000_000) -> float:
    """How much faster two CPU-bound processes finish than one after the other, right now
    (2.0 on an idle 2-core machine; less when other jobs hold cores)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        pool.submit(_burn, 1000).result()  # both started before timing
        pool.submit(_burn, 1000).result()
        serial = _burn(n)
        t0 = time.perf_counter()
        list(pool.map(_burn, [n, n]))
        return 2 * serial / (time.perf_counter() - t0)


def bench_workers(session_dir: Path, recording: str | None) -> None:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.pipeline.feature_build import featurize_recordings

    cfg = DatasetConfig.load(session_dir, cache=False)
    name = recording or cfg.session.recordings[0].name
    print(f"== one recording ({session_dir.name}/{name}) in time chunks: 1 vs 2 worker processes, every frame")
    import resource

    def cpu_s() -> float:  # CPU time of this process and of its finished children
        own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    runs, wall_s = {}, {}
    for w in (1, 2):
        before = load_avg()
        t0, c0 = time.perf_counter(), cpu_s()
        runs[w] = featurize_recordings(cfg, progress=False, scheduler=None, workers=w, names=(name,))[name]
        wall_s[w] = time.perf_counter() - t0
        print(f"  {w} worker(s): {wall_s[w]:.1f} s wall, {cpu_s() - c0:.1f} s CPU for {len(runs[w]['t_s'])} "
              f"frames (load average 1/5/15 min before: {before}; after: {load_avg()})")
    same = all(np.array_equal(runs[1][k], runs[2][k]) for k in ("t_s", "values", "n_points"))
    print(f"  speed-up x{wall_s[1] / wall_s[2]:.2f}; tables identical: {same}; two pure-CPU processes "
          f"against one, just after: x{available_parallelism():.2f} (what the machine gave two processes)")


def bench_skipped(sessions: dict[str, Path]) -> None:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.bags import cloud_times, topic_message_count
    from rainfall_core.pipeline import kept_ranges
    from rainfall_core.pipeline.sources import source_topic

    print("== frames a problem file skips (outside the ground truth's kept ranges)")
    for label, path in sessions.items():
        cfg = DatasetConfig.load(path)
        total = kept = 0
        for rec in cfg.session.recordings:
            topic = source_topic(cfg.session, cfg.noise)
            t = cloud_times(rec.bag, topic) / 1e9
            ranges = kept_ranges(cfg.session, rec)
            total += topic_message_count(rec.bag, topic)
            kept += int(sum(((t >= a) & (t <= b)).sum() for a, b in ranges))
        print(f"  {label}: {total} frames, {kept} in kept ranges: {100 * (1 - kept / total):.0f} % skipped")


def bench_crop_change(demo: Path) -> None:
    from app.state import DatasetSettings, InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig

    print(f"== crop-box change in the inspector: retrain on {demo.name} at new crop sizes (nothing cached); "
          f"load {load_avg()}")
    os.environ["LIDAR_RAINFALL_CACHE"] = tempfile.mkdtemp(prefix="bench-crop-cache-")  # nothing cached
    state = InspectorState([load_session(demo)])
    sid = state.session_ids[0]
    try:
        for size in (10.0, 8.0, 12.0):
            t0 = time.perf_counter()
            entry = state.train(ModelConfig(), DatasetSettings(sid, crop_size_m=size))
            print(f"  crop {size:4.1f} m: {time.perf_counter() - t0:.1f} s (features + fit; fit alone "
                  f"{entry.train_time_s:.2f} s)")
    finally:
        state.close()


def bench_decode(rng: np.random.Generator, quick: bool) -> None:
    print("== decode + crop of one 230k-point PointCloud2 (x y z intensity f32, ring u16, return_type u8, label u8)")
    n = 230_000
    pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"),
                             ("return_type", "u1"), ("label", "u1")])
    r = rng.uniform(1, 80, n)
    az = rng.uniform(0, 2 * np.pi, n)
    pts["x"], pts["y"], pts["z"] = r * np.cos(az), r * np.sin(az), rng.uniform(-2, 4, n)
    pts["x"][::50] = np.nan  # no-return points
    ts = ros2_typestore()
    msg = encode_pointcloud2(pts, stamp_ns=1, frame_id="lidar", point_step=24)
    raw = bytes(ts.serialize_cdr(msg, msg.__msgtype__))
    dec = ts.deserialize_cdr(raw, msg.__msgtype__)
    number = 20 if quick else 100
    t_fused = best_of(lambda: decode_pointcloud2(dec, bounds=BOX.bounds), repeats=5, number=number)
    t_two = best_of(lambda: crop(decode_pointcloud2(dec), BOX), repeats=5, number=number // 4)
    kept = len(decode_pointcloud2(dec, bounds=BOX.bounds))
    print(f"  decode with crop bounds: {t_fused * 1e3:.2f} ms ({kept} points kept); "
          f"full decode, then crop: {t_two * 1e3:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--demo", help="demo session folder (simulated into --work if missing)")
    ap.add_argument("--primary", help="primary session folder (simulated with 120 s segments if missing)")
    ap.add_argument("--workers-session", help="session for the 1-vs-2-workers run (default: --primary)")
    ap.add_argument("--workers-recording", help="its recording (default: the first)")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "lidar-rainfall-bench"))
    ap.add_argument("--baseline", default=BASELINE_REF, help="git commit whose EMST is today's code")
    ap.add_argument("--previous", help="a git commit whose EMST is timed too, beside the new and the baseline "
                                       "(real and synthetic sections)")
    ap.add_argument("--only", default="real,synthetic,dense,crossover,allin,workers,skipped,crop,decode",
                    help="comma-separated sections")
    args = ap.parse_args()
    os.environ.setdefault("LIDAR_RAINFALL_CACHE", str(Path(args.work) / "cache"))
    only = set(args.only.split(","))
    rng = np.random.default_rng(2024)
    baseline = load_baseline(args.baseline)
    previous = load_baseline(args.previous) if args.previous else None
    if previous:
        warm = np.random.default_rng(0)  # its own draws: the clouds below stay the same with or without it
        previous.emst_length(clustered(warm, 2000)), previous.emst_length(clustered(warm, 50))  # compile
    print(f"numpy {np.__version__}, {os.cpu_count()} CPUs, load average {load_avg()}, baseline {args.baseline}"
          + (f", previous {args.previous}" if previous else ""))
    emst_length(clustered(rng, 2000)), emst_length(clustered(rng, 50))  # compile / load the kernels
    sessions = ensure_sessions(args)
    real: list[np.ndarray] = []
    if "real" in only or "crossover" in only:
        for label, path in sessions.items():
            frames, every = real_frames(path, 250 if args.quick else 1000)
            real += frames
            if "real" in only:
                bench_emst_classes(f"real frames of the {label} session (every {every}th frame)", frames,
                                   baseline, previous, 2 if args.quick else 3)
    if "synthetic" in only:
        bench_emst_synthetic(rng, baseline, previous, args.quick)
    if "dense" in only:
        bench_dense(rng, baseline, args.quick)
    if "crossover" in only:
        bench_crossover(rng, real, args.quick)
    if "allin" in only:
        bench_all_in(sessions["primary"], baseline, args.quick)
    if "workers" in only:
        bench_workers(Path(args.workers_session) if args.workers_session else sessions["primary"],
                      args.workers_recording)
    if "skipped" in only:
        bench_skipped(sessions)
    if "crop" in only:
        bench_crop_change(sessions["demo"])
    if "decode" in only:
        bench_decode(rng, args.quick)


if __name__ == "__main__":
    main()
