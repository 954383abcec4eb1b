"""Velodyne decoding, per revolution: the per-packet decoder (velodyne-decoder's C++ stream
decoder) against the bulk decoder (``rainfall_core.io.packet_batch``) at the full 250 m reach and
at a crop box's reach, on simulated full-resolution VLS-128 revolutions (the hall, 30 mm/h,
every beam), single and dual return. CPU ms per revolution (``time.process_time``), the first
revolution of each decoder left out; every variant runs twice and the second run is reported.

Run by hand (not a test)::

    python3 benchmarks/bench_decoder.py [--frames 8] [--reach-m 15]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def revolutions(mode: str, n: int, rate_mmh: float = 30.0):
    """(format, sensor, [(packets as bytes, their times s)]) of ``n`` simulated full-resolution
    VLS-128 revolutions (``mode``: strongest | dual) of the hall at ``rate_mmh``
    (also the frames of ``bench_live.py``'s part 1)."""
    from rainfall_core.io.velodyne import encode_grid, format_for_sensor, frame_to_grid
    from rainfall_core.simulation import load_sensor
    from rainfall_core.simulation.frame import FrameSimulator, RawCloudOptions
    from rainfall_core.simulation.scene import make_scene
    from rainfall_core.simulation.trajectory import Stationary

    sensor = dataclasses.replace(load_sensor("vls128"), return_mode=mode)
    fmt = format_for_sensor(sensor)
    sim = FrameSimulator(sensor, make_scene("hall"), raw=RawCloudOptions(mode="full"))
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        pts = sim.frame(rng, rate_mmh, Stationary().pose(0.0)).raw
        assert pts is not None  # RawCloudOptions(mode="full") makes the raw cloud
        packets, times = encode_grid(frame_to_grid(pts, sensor, fmt, mode), fmt, mode,
                                     frame_start_s=1772582400.0 + 0.1 * k, frame_rate_hz=10.0)
        out.append(([p.tobytes() for p in packets], times))
    return fmt, sensor, out


def feed_revolution(dec, packets, stamps):
    """Feed one revolution's packets (bytes, host times s) to ``dec``; the revolution they closed
    (the previous one: a revolution ends when the next one's first packet comes), or None."""
    rev = None
    for data, t in zip(packets, stamps):
        got = dec.feed(float(t), data)
        rev = got if got is not None else rev
    return rev


def decode_ms(fmt, sensor, frames, **options) -> tuple[float, int]:
    """Mean CPU ms and points of a revolution through a fresh ``PacketDecoder(**options)``."""
    from rainfall_core.io.packet_decoder import PacketDecoder
    from rainfall_core.io.velodyne import sensor_calibration

    dec = PacketDecoder(fmt, calibration=sensor_calibration(sensor), **options)
    times, points = [], []
    for packets, stamps in frames:
        c0 = time.process_time()
        rev = feed_revolution(dec, packets, stamps)
        if rev is not None:
            times.append(time.process_time() - c0)
            points.append(len(rev[1]))
    return 1e3 * float(np.mean(times[1:])), int(np.mean(points))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8, help="revolutions per return mode")
    ap.add_argument("--reach-m", type=float, default=15.0, help="the crop box's reach of the third variant")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f} ({os.cpu_count()} CPUs)")
    variants = (("per-packet (velodyne-decoder)", {"bulk": False}), ("bulk, 250 m", {"bulk": True}),
                (f"bulk, {args.reach_m:g} m", {"bulk": True, "max_range_m": args.reach_m}))
    for mode in ("strongest", "dual"):
        fmt, sensor, frames = revolutions(mode, max(args.frames, 2))
        base = None
        for label, options in variants:
            decode_ms(fmt, sensor, frames, **options)  # the first run warms the decoder up
            ms, n = decode_ms(fmt, sensor, frames, **options)
            base = ms if base is None else base
            print(f"  {mode:9s} {label:30s} {ms:6.1f} ms CPU a revolution ({n} points)   ratio to per-packet "
                  f"{ms / base:.2f}")
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
