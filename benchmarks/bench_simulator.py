"""Benchmark of the rain simulator (run by hand; prints figures, never a pass/fail test).

    python3 benchmarks/bench_simulator.py            # frames, demo session, primary estimate
    python3 benchmarks/bench_simulator.py --full-primary   # also simulate the whole primary preset

Figures:
- one VLS-128 frame (230,400 beams) with rain at 15 and 50 mm/h: the rain-noise cloud only (what
  the primary preset writes), and with the full-resolution raw cloud; target <= 100 ms;
- baseline in the same run: sampling every drop in every beam (the naive method), measured on a
  slice of the beams and scaled to a frame; the ratio is the speed-up of the thinned process;
- the demo session end to end (target <= 60 s, <= 250 MB);
- the primary session (27,000 frames) estimated from a shortened run (or measured with
  --full-primary; budget ~8 min, <= 2 GB).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rainfall_core.dsd import make_dsd  # noqa: E402
from rainfall_core.simulation import load_preset, simulate_session  # noqa: E402
from rainfall_core.simulation.frame import FrameSimulator, RawCloudOptions  # noqa: E402
from rainfall_core.simulation.rain import DetectionTable  # noqa: E402
from rainfall_core.simulation.scene import make_scene  # noqa: E402
from rainfall_core.simulation.sensors import load_sensor  # noqa: E402
from rainfall_core.simulation.trajectory import FigureOfEight, Stationary  # noqa: E402


def per_frame_ms(sim: FrameSimulator, rate: float, n: int, *, moving: bool = False) -> float:
    rng = np.random.default_rng(0)
    traj = FigureOfEight() if moving else Stationary()
    sim.frame(rng, rate, traj.pose(0.0))  # tables and caches
    times = []
    for k in range(n):
        t0 = time.perf_counter()
        sim.frame(rng, rate, traj.pose(0.1 * (k + 1)))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def naive_frame_ms(rate: float, n_beams_slice: int = 1500) -> tuple[float, float]:
    """Every drop in every beam volume (Poisson in range and diameter, power of each against the
    threshold), over ``n_beams_slice`` beams, scaled to 230,400 beams. Returns (ms, drops/frame)."""
    sensor = load_sensor("vls128")
    dsd = make_dsd("marshall-palmer", rate)
    table = DetectionTable(sensor, dsd)
    rng = np.random.default_rng(1)
    r_max = 25.0
    d_grid = np.linspace(0.0, dsd.d_max_mm, 2000)
    cdf = np.cumsum(dsd.density(d_grid))
    cdf /= cdf[-1]
    r = np.linspace(sensor.min_range_m, r_max, 2000)
    area = np.pi * np.prod(sensor.beam_widths_m(r, rate), axis=0) / 4.0
    vol_cdf = np.cumsum(area)
    per_beam = float(np.trapezoid(area, r)) * dsd.total_per_m3()
    t0 = time.perf_counter()
    total = 0
    for _ in range(n_beams_slice):
        n = rng.poisson(per_beam)
        total += n
        rr = np.interp(rng.random(n) * vol_cdf[-1], vol_cdf, r)
        dd = np.interp(rng.random(n), cdf, d_grid)
        q = rng.random(n) * 10.0
        p = 2.0 * table.p0(dd, rr) * np.exp(-q)
        _ = p > table.threshold
    dt = time.perf_counter() - t0
    scale = sensor.n_beams / n_beams_slice
    return 1e3 * dt * scale, total * scale


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full-primary", action="store_true", help="simulate the whole primary preset")
    ap.add_argument("--frames", type=int, default=60, help="frames per timing (default 60)")
    args = ap.parse_args()
    sensor = load_sensor("vls128")
    hall = make_scene("hall")
    print(f"VLS-128: {sensor.n_beams} beams per frame")

    noise_only = FrameSimulator(sensor, hall)
    full = FrameSimulator(sensor, hall, raw=RawCloudOptions(mode="full"))
    print("\n== one frame (median ms) ==")
    for rate in (15.0, 50.0):
        a = per_frame_ms(noise_only, rate, args.frames)
        m = per_frame_ms(noise_only, rate, args.frames, moving=True)
        b = per_frame_ms(full, rate, max(args.frames // 4, 5))
        base_ms, drops = naive_frame_ms(rate)
        print(f"{rate:4.0f} mm/h  rain-noise only: {a:6.2f} ms (moving {m:6.2f} ms)   with full raw cloud: "
              f"{b:6.1f} ms   naive baseline ({drops / 1e6:.1f} M drops): {base_ms:8.0f} ms   "
              f"speed-up x{base_ms / a:,.0f}")

    print("\n== demo session (sample_configs/sim_demo.toml) ==")
    tmp = Path(tempfile.mkdtemp(prefix="bench-sim-"))
    try:
        demo = load_preset(ROOT / "sample_configs" / "sim_demo.toml")
        t0 = time.perf_counter()
        simulate_session(demo, tmp / "demo", progress=False)
        dt = time.perf_counter() - t0
        size = folder_bytes(tmp / "demo")
        print(f"{demo.n_frames} frames in {dt:.1f} s ({1e3 * dt / demo.n_frames:.2f} ms/frame, target <= 60 s), "
              f"{size / 2**20:.0f} MB on disk (target <= 250 MB)")

        print("\n== primary session (sample_configs/sim_primary.toml, 27,000 frames) ==")
        primary = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
        if args.full_primary:
            run, label = primary, "measured"
        else:
            run, label = primary.with_overrides(segment_duration_s=30.0), "estimated from 30 s segments"
        t0 = time.perf_counter()
        simulate_session(run, tmp / "primary", progress=False)
        dt = time.perf_counter() - t0
        size = folder_bytes(tmp / "primary")
        scale = primary.n_frames / run.n_frames
        print(f"{label}: {run.n_frames} frames in {dt:.1f} s ({1e3 * dt / run.n_frames:.2f} ms/frame) -> "
              f"{dt * scale / 60:.1f} min and {size * scale / 2**30:.2f} GB for {primary.n_frames} frames "
              f"(budget ~8 min, 2 GB)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
