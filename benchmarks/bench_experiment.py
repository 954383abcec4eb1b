"""Benchmark: the full primary study (simulate + features + all models), against the 20 min budget.

Run by hand (never as a test)::

    python3 benchmarks/bench_experiment.py [--config sample_configs/experiments_primary.toml]
                                           [--cache-dir /tmp/bench-sessions] [--keep DIR]

With a fresh ``--cache-dir`` (the default: a new temporary folder) the session is simulated and
every frame feature computed from scratch. Prints the time of each stage, the total as a share of
the 20 min budget, and what the caches save: the same study run a second time (session and frame
tables cached) as the baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rainfall_core.experiments import load_experiment_config, run_experiment  # noqa: E402

BUDGET_S = 20 * 60


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "sample_configs" / "experiments_primary.toml")
    ap.add_argument("--cache-dir", type=Path, default=None, help="session cache (default: a new temporary folder)")
    ap.add_argument("--keep", type=Path, default=None, help="write the experiment output here (default: discarded)")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench-experiment-"))
    cache = args.cache_dir or tmp / "sessions"
    out = args.keep or tmp / "out"
    try:
        t0 = time.perf_counter()
        cfg = load_experiment_config(args.config, cache_dir=cache)
        t_cfg = time.perf_counter() - t0
        res = run_experiment(cfg, out, progress=True, force=args.keep is not None)
        total = time.perf_counter() - t0
        t = res["timing"]
        print(f"\nconfig validation          {t_cfg:8.2f} s")
        print(f"simulate session           {t['simulate_s']:8.1f} s"
              + ("  (re-used from cache)" if res["session"].get("reused") else ""))
        for j in t["frame_tables"]:
            label = f"{j['recording']} {j['crop_size_m']:g} m"
            print(f"frame table {label:<18} {j['seconds']:8.1f} s  ({j['frames']} frames, "
                  f"{1000 * j['seconds'] / max(1, j['frames']):.2f} ms/frame, ~{j['mean_points']:.0f} points)")
        print(f"all frame tables (parallel) {t['frame_tables_wall_s']:7.1f} s wall")
        for b in t["feature_builds"]:
            d = b["dataset"]
            label = f"{d['duration_s']:g} s / {d['crop_size_m']:g} m / {'+'.join(d['platforms'])}"
            print(f"windows {label:<30} {b['seconds']:8.2f} s  ({b['n_train']} + {b['n_val']} windows)")
        trains = {rid: r["timing"]["train_s"] for rid, r in res["runs"].items() if r["same_as"] is None}
        print(f"training {len(trains)} models             {sum(trains.values()):8.1f} s "
              f"(sum; max {max(trains.values()):.1f} s)")
        for ff in t["frame_features"]:
            print(f"frame features at {ff['points']:5d} points  {1000 * ff['seconds_median']:8.2f} ms")
        inf = t["inference"]
        print(f"inference per sample       {1000 * inf['seconds_per_sample_single']:8.2f} ms (one at a time), "
              f"{1000 * inf['seconds_per_sample_batch']:.3f} ms (batch)")
        print(f"\ntotal (cold)               {total:8.1f} s = {total / 60:.1f} min "
              f"= {total / BUDGET_S:.0%} of the 20 min budget")
        # Baseline in the same run: the same study again, with the session and frame tables cached.
        t1 = time.perf_counter()
        warm = run_experiment(cfg, tmp / "warm", progress=False)
        total_warm = time.perf_counter() - t1
        cold_f, warm_f = t["frame_tables_wall_s"], warm["timing"]["frame_tables_wall_s"]
        print(f"total (warm re-run)        {total_warm:8.1f} s  (frame tables {warm_f:.1f} s vs {cold_f:.1f} s cold: "
              f"x{cold_f / max(warm_f, 1e-9):.0f})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
