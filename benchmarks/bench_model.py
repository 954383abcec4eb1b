"""Benchmark of the core model (run by hand: ``python3 benchmarks/bench_model.py``).

Setting of the issue: 1000 training samples x 9 features, depth 2 ([20, 10, 40]), degree-2
basis (55 terms per node). Targets: training <= 1 s, batch inference >= 100,000 samples/s.

Baselines measured in the same run with this project's own code:
- training: the same tree, but each gate's local variational parameters xi updated one sample at
  a time in a Python loop (what the published implementation does);
- inference: ``model.posterior`` called one sample at a time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from rainfall_core.model import MixtureOfExperts, vb_logistic
from rainfall_core.model._threads import single_blas_thread
from rainfall_core.model.vb_logistic import VBLogisticRegression, jj_lambda


def make_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """9 lidar-like features whose relation to the rain rate changes with the rate."""
    y = rng.gamma(1.4, 16.0, n)
    regime = np.searchsorted([10.0, 20.0, 40.0], y)
    base = np.log1p(y)
    cols = [
        40 * base + 5 * regime + rng.normal(0, 4, n),          # mean count
        6 * np.sqrt(y) + rng.normal(0, 2, n),                  # std count
        0.3 - 0.02 * base + 0.01 * regime + rng.normal(0, 0.01, n),  # mean intensity
        0.28 - 0.015 * base + rng.normal(0, 0.01, n),          # median intensity
        0.05 + 0.002 * y ** 0.7 + rng.normal(0, 0.005, n),     # std intensity
        3.0 + 0.4 * base - 0.1 * regime + rng.normal(0, 0.1, n),  # mean range
        1.0 + 0.05 * base + rng.normal(0, 0.05, n),            # std range
        1.2 - 0.08 * base + rng.normal(0, 0.03, n),            # mean MST
        0.1 + 0.01 * base + rng.normal(0, 0.01, n),            # std MST
    ]
    return np.column_stack(cols), y


def _loop_fit(Phi, t, *, weights=None, prior=(1.0, 1.0), tol=1e-6, max_iter=1000, xi_init=1.0):
    """VB logistic regression with the xi update in a per-sample Python loop (the baseline)."""
    a0, b0 = prior
    N, P = Phi.shape
    w = np.ones(N) if weights is None else weights
    r = Phi.T @ (w * (t - 0.5))
    xi = np.full(N, xi_init)
    a_n = a0 + 0.5 * P
    e_a = a0 / b0
    prev = None
    for it in range(1, max_iter + 1):
        prec = e_a * np.eye(P) + 2.0 * (Phi.T * (w * jj_lambda(xi))) @ Phi
        S = np.linalg.inv(prec)
        m = S @ r
        b_n = b0 + 0.5 * (m @ m + np.trace(S))
        e_a = a_n / b_n
        second = S + np.outer(m, m)
        for n in range(N):  # one sample at a time
            xi[n] = np.sqrt(Phi[n] @ second @ Phi[n])
        act = Phi @ m
        bound = float(np.sum(w * (vb_logistic.log_sigmoid(xi) + (t - 0.5) * act - 0.5 * xi)))
        if prev is not None and abs(bound - prev) < tol:
            break
        prev = bound
    return it


def bench_training(X, y, repeats: int, baseline: bool) -> None:
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        model = MixtureOfExperts(2, degree=2).fit(X, y)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    best, med = min(times), statistics.median(times)
    iters = [g["n_iter"] for g in model.training_metrics_["gates"]]
    print(f"training, depth 2, {X.shape[0]} x {X.shape[1]}: best {best:.3f} s, median {med:.3f} s wall, "
          f"best {min(cpu):.3f} s CPU (includes the final training-set posterior); gate iterations {iters}  "
          f"[target <= 1 s: {'met' if med <= 1.0 else 'NOT met'}]")
    # gates only, vectorized vs per-sample xi loop, on the same balanced training sets
    sets = []
    rng = np.random.default_rng(0)
    for g in model.gates_:
        if g.basis is None:  # a dead gate (no windows in its range) has nothing to fit
            continue
        lo, hi = g.range
        mask = (y >= lo) & (y < hi)
        labels = (y[mask] >= g.threshold).astype(float)
        n_pos = int(labels.sum())
        minority = np.flatnonzero(labels == (1.0 if n_pos < len(labels) - n_pos else 0.0))
        extra = rng.choice(minority, size=abs(len(labels) - 2 * n_pos), replace=True)
        weights = 1.0 + np.bincount(extra, minlength=len(labels))
        sets.append((g.basis.transform(X[mask]), labels, weights))
    t0 = time.perf_counter()
    with single_blas_thread():
        for Phi, labels, weights in sets:
            VBLogisticRegression.fit(Phi, labels, weights=weights)
    vec = time.perf_counter() - t0
    print(f"  gates only, vectorized xi: {vec:.3f} s")
    if baseline:
        t0 = time.perf_counter()
        with single_blas_thread():  # same BLAS setting as the model's own training
            for Phi, labels, weights in sets:
                _loop_fit(Phi, labels, weights=weights)
        loop = time.perf_counter() - t0
        print(f"  gates only, per-sample xi loop (baseline): {loop:.2f} s  -> vectorized is {loop / vec:.0f}x faster")


def bench_inference(X, y, n_batch: int, n_single: int, repeats: int) -> None:
    model = MixtureOfExperts(2, degree=2).fit(X, y)
    rng = np.random.default_rng(1)
    Xb, _ = make_data(rng, n_batch)
    model.posterior(Xb[:1000])  # warm-up (caches the folded node weights)
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        model.posterior(Xb)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    rate = n_batch / min(times)
    rate_med = n_batch / statistics.median(times)
    print(f"  (CPU time of the batch runs: best {n_batch / min(cpu):,.0f} samples per CPU-second; with BLAS "
          "threads CPU time can exceed wall time)")
    t0 = time.perf_counter()
    for i in range(n_single):
        model.posterior(Xb[i : i + 1])
    single = (time.perf_counter() - t0) / n_single
    print(f"batch inference, {n_batch} samples: best {rate:,.0f} samples/s, median {rate_med:,.0f} samples/s "
          f"[target >= 100,000/s: {'met' if rate_med >= 1e5 else 'NOT met'}]")
    print(f"one sample at a time (baseline, {n_single} calls): {single * 1e3:.3f} ms/sample = {1 / single:,.0f} "
          f"samples/s  -> batch is {rate_med * single:.0f}x faster")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--single", type=int, default=2000)
    parser.add_argument("--no-baseline", action="store_true", help="skip the slow per-sample xi training baseline")
    args = parser.parse_args()
    X, y = make_data(np.random.default_rng(0), 1000)
    print(f"machine load (1-min average): {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; wall-clock figures are "
          "only meaningful when the machine is otherwise idle")
    bench_training(X, y, args.repeats, baseline=not args.no_baseline)
    bench_inference(X, y, args.batch, args.single, args.repeats)


if __name__ == "__main__":
    main()
