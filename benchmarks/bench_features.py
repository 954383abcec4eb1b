"""Benchmarks of the feature pipeline (run by hand: ``python3 benchmarks/bench_features.py``).

1. Exact EMST of 524 and 2093 uniform points in a 10 x 10 x 5 m box against two dense-distance-
   matrix baselines measured in the same run: Prim's algorithm (one vectorized row update per
   added vertex) and scipy's csgraph MST on the dense matrix.
2. A session's windows at 15 s / 1 s step (10 Hz, ~524 noise points per frame): per-frame features
   once + windowed statistics, against featurizing every window from its own frames (with our
   MST, and with the dense-matrix MST, timed on a few windows and scaled to all).
3. Decoding and cropping one 230k-point PointCloud2 message (VLS-128-like layout).

Prints figures and ratios; no pass/fail. Options: ``--quick`` for fewer repeats.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.spatial.distance import cdist

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainfall_core.features.mst import prim_dense_mst_length  # noqa: E402
from rainfall_core.features import FRAME_FEATURES, MstNormalizer, emst_length, frame_features  # noqa: E402
from rainfall_core.features.windows import compute_windows  # noqa: E402
from rainfall_core.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2  # noqa: E402
from rainfall_core.io.rostypes import ros2_typestore  # noqa: E402
from rainfall_core.preprocess import CropBox, crop  # noqa: E402

BOX = CropBox(10.0)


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




def csgraph_dense(points: np.ndarray) -> float:
    """scipy's MST on the dense distance matrix."""
    return float(minimum_spanning_tree(cdist(points, points)).sum())


def cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    xyz = rng.uniform(BOX.lower, BOX.upper, (n, 3))
    pts["x"], pts["y"], pts["z"] = xyz.T
    pts["intensity"] = rng.uniform(0, 30, n)
    return pts


def bench_mst(rng: np.random.Generator, quick: bool) -> None:
    print("== exact EMST, uniform points in a 10 x 10 x 5 m box")
    for n in (524, 2093):
        pts = rng.uniform(BOX.lower, BOX.upper, (n, 3))
        ours = emst_length(pts)
        assert abs(ours - prim_dense_mst_length(pts)) < 1e-9 * ours and abs(ours - csgraph_dense(pts)) < 1e-9 * ours
        t_ours = best_of(lambda: emst_length(pts), repeats=5, number=10 if quick else 40)
        t_prim = best_of(lambda: prim_dense_mst_length(pts), repeats=3, number=2 if quick else 5)
        t_csg = best_of(lambda: csgraph_dense(pts), repeats=3, number=1 if quick else 3)
        print(f"  n={n:5d}: ours {t_ours * 1e3:7.2f} ms | dense Prim {t_prim * 1e3:8.2f} ms "
              f"(x{t_prim / t_ours:5.1f}) | dense csgraph {t_csg * 1e3:8.2f} ms (x{t_csg / t_ours:6.1f})")


def bench_windows(rng: np.random.Generator, quick: bool) -> None:
    print("== windows at 15 s / 1 s step, 10 Hz, ~524 points per frame")
    n_frames = 450 if quick else 900  # 45 s / 90 s of data
    frames = [cloud(rng, int(rng.poisson(524))) for _ in range(n_frames)]
    t = 1.7e9 + 0.1 * np.arange(n_frames)
    target = np.full(n_frames, 20.0)
    norm = MstNormalizer.for_box(BOX)
    J, S = 150, 10

    def ours() -> np.ndarray:
        values = np.array([frame_features(f, BOX, norm, FRAME_FEATURES) for f in frames])
        return compute_windows(values, t, target, frames_per_window=J, step_frames=S).X

    t0 = time.perf_counter()
    X = ours()
    t_ours = time.perf_counter() - t0
    n_win = len(X)

    def per_window(k: int, mst) -> np.ndarray:
        s = k * S
        rows = []
        for f in frames[s:s + J]:
            xyz = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float64)
            n = len(xyz)
            rows.append([n, f["intensity"].mean(), np.linalg.norm(xyz, axis=1).mean(),
                         mst(xyz) / norm.expected_length_m(n)])
        rows = np.asarray(rows)
        return np.ravel(np.column_stack([rows.mean(0), rows.std(0)]))

    sample = 3 if quick else 5  # windows timed for the slow baselines; scaled to all windows
    t0 = time.perf_counter()
    for k in range(sample):
        np.testing.assert_allclose(per_window(k, emst_length), X[k], rtol=1e-5)
    t_fast_each = (time.perf_counter() - t0) / sample
    t0 = time.perf_counter()
    per_window(0, csgraph_dense)
    t_dense_each = time.perf_counter() - t0
    print(f"  {n_frames} frames, {n_win} windows of {J} frames")
    print(f"  ours (frame features once + windows): {t_ours:.2f} s total")
    print(f"  per-window featurization, our EMST:   {t_fast_each:.2f} s per window, "
          f"{t_fast_each * n_win:.1f} s for all (x{t_fast_each * n_win / t_ours:.1f})")
    print(f"  per-window featurization, dense MST:  {t_dense_each:.2f} s per window, "
          f"{t_dense_each * n_win:.1f} s for all (x{t_dense_each * n_win / t_ours:.0f})")
    t_w = best_of(lambda: compute_windows(np.array([[len(f), 1.0, 2.0, 3.0] for f in frames]), t, target,
                                          frames_per_window=J, step_frames=S), repeats=3, number=5)
    print(f"  window statistics alone: {t_w * 1e3:.2f} ms")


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
    t_deser = best_of(lambda: decode_pointcloud2(ts.deserialize_cdr(raw, msg.__msgtype__), bounds=BOX.bounds),
                      repeats=5, number=number)
    kept = len(decode_pointcloud2(dec, bounds=BOX.bounds))
    print(f"  decode with crop bounds: {t_fused * 1e3:.2f} ms ({kept} points kept)")
    print(f"  deserialize CDR + decode with crop: {t_deser * 1e3:.2f} ms")
    print(f"  full decode, then crop: {t_two * 1e3:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("LIDAR_RAINFALL_CACHE", str(Path(tempfile.gettempdir()) / "lidar-rainfall-bench-cache"))
    rng = np.random.default_rng(2024)
    print(f"numpy {np.__version__}, {os.cpu_count()} CPUs")
    bench_mst(rng, args.quick)
    bench_decode(rng, args.quick)
    bench_windows(rng, args.quick)


if __name__ == "__main__":
    main()
