"""Benchmark of model selection (run by hand: ``python3 benchmarks/bench_tune.py``).

Setting of issue 11: 1000 training windows x 8 features, ~40 candidate trees (depths 0-3, the
paper's and data-derived thresholds, degrees 1 and 2, two weight priors, threshold refinement),
5 grouped folds. Target: <= 60 s on this 2-core machine with both cores.

Data: the lidar-like feature model of ``bench_model.make_data`` (8 of its 9: no median intensity), in
25 constant-rate segments of 40 overlapping-window-like samples each (set points drawn like the
rain rates there, 4 % fluctuation inside a segment), so the folds hold out whole segments as on
real sessions. Baseline in the same run: the same search on one process.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from rainfall_core.model.selection import TuneSettings, tune
from rainfall_core.problem import make_problem


def segment_data(rng: np.random.Generator, n_segments: int = 25, per_segment: int = 40):
    """(X (N, 8), y (N,), groups (N,)): segments whose windows scatter around a set point."""
    set_points = np.sort(rng.gamma(1.4, 16.0, n_segments)) + 0.5
    Xs, ys, gs = [], [], []
    for i, r in enumerate(set_points):
        y = np.maximum(r * (1 + 0.04 * rng.standard_normal(per_segment)), 0.1)
        Xi = _features_for(rng, y)
        Xs.append(Xi)
        ys.append(y)
        gs += [f"seg:{i}"] * per_segment
    return np.vstack(Xs), np.concatenate(ys), np.array(gs)


def _features_for(rng: np.random.Generator, y: np.ndarray) -> np.ndarray:
    """make_data's feature model for given targets (8 features: median intensity dropped)."""
    n = len(y)
    regime = np.searchsorted([10.0, 20.0, 40.0], y)
    base = np.log1p(y)
    cols = [
        40 * base + 5 * regime + rng.normal(0, 4, n), 6 * np.sqrt(y) + rng.normal(0, 2, n),
        0.3 - 0.02 * base + 0.01 * regime + rng.normal(0, 0.01, n), 0.05 + 0.002 * y ** 0.7 + rng.normal(0, 0.005, n),
        3.0 + 0.4 * base - 0.1 * regime + rng.normal(0, 0.1, n), 1.0 + 0.05 * base + rng.normal(0, 0.05, n),
        1.2 - 0.08 * base + rng.normal(0, 0.03, n), 0.1 + 0.01 * base + rng.normal(0, 0.01, n),
    ]
    return np.column_stack(cols)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-baseline", action="store_true", help="only the 2-process run")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    X, y, g = segment_data(rng)
    names = [f"f{i}" for i in range(X.shape[1])]
    p = make_problem(X, y, X[:0], y[:0], names, group_train=g)
    print(f"problem: {X.shape[0]} x {X.shape[1]}, {len(np.unique(g))} segments; cpus {os.cpu_count()}; "
          f"load average before {os.getloadavg()}")
    runs = [("2 processes", 2)] + ([] if args.skip_baseline else [("1 process (baseline)", 1)])
    times = {}
    for label, workers in runs:
        t0 = time.perf_counter()
        r = tune(p, settings=TuneSettings(workers=workers))
        times[workers] = time.perf_counter() - t0
        fits = len(r.rows) * r.folds.n_folds
        print(f"{label}: {times[workers]:.1f} s for {len(r.rows)} candidates ({fits} fold fits, "
              f"{r.folds.describe()}); best {r.best.candidate.describe()} CV RMSE {r.best.rmse:.3f}; "
              f"load average {os.getloadavg()}")
    if 1 in times:
        print(f"speed-up of 2 processes over 1: {times[1] / times[2]:.2f}x")


if __name__ == "__main__":
    main()
