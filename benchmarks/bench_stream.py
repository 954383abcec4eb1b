"""Speed of the simulator as a sensor: ``rainfall simulate --stream`` / ``rainfall demo --live``'s
stream path, before and after, in the same run.

Usage::

    python3 benchmarks/bench_stream.py [--frames 150] [--repeats 3] [--rate 30] [--baseline 1fd880f]

Each variant simulates the demo preset's VLS-128 (dual return, full raw cloud: the sensor sends
every beam) at a fixed set point and sends every frame's packets over loopback as fast as it can
(``stream_udp(realtime=False)`` to a socket that drains them), taking turns in every repeat:

* ``after``: today's stream path (points placed on the firing grid by their beam; a parked
  vehicle's solid echoes kept per table rate);
* ``before``: today's physics through the former path (every point's beam recovered from its
  coordinates, ``frame_to_grid``; the solid echoes recomputed every frame);
* ``baseline``: the whole package at git commit ``--baseline`` (the former physics too), run in a
  subprocess from a ``git archive`` of that commit.

Printed per variant: frames per second (wall), CPU ms per frame, packets per second, and the load
average. The sensor makes 10 frames a second: a stream path must stay above that on one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRESET = ROOT / "sample_configs" / "sim_demo.toml"


def _drain(sock: socket.socket, stop: threading.Event) -> None:
    sock.settimeout(0.2)
    while not stop.is_set():
        try:
            sock.recv(2048)
        except (TimeoutError, OSError):
            continue


def measure(frames: int, rate_mmh: float, variant: str) -> dict:
    """Stream ``frames`` frames of the demo preset at ``rate_mmh`` with ``variant``; timings."""
    from rainfall_core.simulation import load_preset

    try:
        from rainfall_core.io.velodyne import POSITION_PORT  # noqa: F401  (today's layout)
    except ImportError:
        pass
    from rainfall_core.live import simsensor

    preset = load_preset(PRESET)
    recs = tuple(dataclasses.replace(r, segments=(dataclasses.replace(r.segments[0], rate_mmh=rate_mmh,
                                                                      duration_s=frames / 10.0 + 1.0),))
                 for r in preset.recordings[:1])
    preset = dataclasses.replace(preset, recordings=recs, transition_s=0.0)
    it = simsensor.sensor_frames(preset, max_frames=frames + 5)
    warm = [next(it) for _ in range(5)]  # detection tables and the parked vehicle's cast
    del warm

    def frames_of(source):
        for f in source:
            if variant == "before":
                f = dataclasses.replace(f, beam=None, range_m=None)  # the former path: invert every point
            yield f

    if variant == "before":
        # Recompute the solid echoes every frame, as the former path did.
        sim_frames = _no_solid_cache(it)
    else:
        sim_frames = it
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    stop = threading.Event()
    th = threading.Thread(target=_drain, args=(rx, stop), daemon=True)
    th.start()
    c0, w0 = time.process_time(), time.perf_counter()
    stats = simsensor.stream_udp(frames_of(sim_frames), preset.sensor, "127.0.0.1", rx.getsockname()[1],
                                 realtime=False, position_port=None)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    stop.set()
    th.join()
    rx.close()
    n = stats.frames
    return {"variant": variant, "frames": n, "fps": n / wall, "cpu_ms_per_frame": 1e3 * cpu / n,
            "packets_per_s": stats.packets / wall, "load": os.getloadavg()[0]}


def _no_solid_cache(frames):
    """Frames with the simulator's per-rate solid cache emptied before each one."""
    import gc

    sim = None
    for obj in gc.get_objects():  # the generator's FrameSimulator
        if type(obj).__name__ == "FrameSimulator":
            sim = obj
    for f in frames:
        if sim is not None and hasattr(sim, "_solid_cache"):
            sim._solid_cache = None
        yield f


def baseline(ref: str, frames: int, rate_mmh: float) -> dict:
    """``measure`` run on the package of git commit ``ref`` (its own physics and stream path)."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        code = (f"import json, sys; sys.path.insert(0, {tmp!r}); sys.path.insert(1, {str(ROOT / 'benchmarks')!r});"
                f"import bench_stream as b; b.PRESET = __import__('pathlib').Path({str(PRESET)!r});"
                f"print(json.dumps(b.measure({frames}, {rate_mmh}, 'baseline')))")
        env = {**os.environ, "PYTHONPATH": tmp}
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env,
                             cwd=tmp).stdout
        res = json.loads(out.strip().splitlines()[-1])
        res["variant"] = f"baseline {ref}"
        return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=30.0, help="set point (mm/h) streamed")
    ap.add_argument("--baseline", default="1fd880f", help="git commit of the former package ('' to skip)")
    args = ap.parse_args()
    print(f"stream path, demo preset (VLS-128 dual return, full raw cloud), {args.rate:g} mm/h, "
          f"{args.frames} frames per run; load average {os.getloadavg()}")
    rows = []
    for k in range(args.repeats):
        for variant in ("after", "before"):
            rows.append(measure(args.frames, args.rate, variant))
        if args.baseline:
            rows.append(baseline(args.baseline, args.frames, args.rate))
        for r in rows[-3:]:
            print(f"  run {k + 1}: {r['variant']:>18}: {r['fps']:6.1f} frames/s, {r['cpu_ms_per_frame']:6.1f} CPU ms "
                  f"per frame, {r['packets_per_s']:7.0f} packets/s (load {r['load']:.2f})")
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    print("summary (min-max over repeats):")
    for v, rs in by.items():
        fps = [r["fps"] for r in rs]
        cpu = [r["cpu_ms_per_frame"] for r in rs]
        print(f"  {v:>18}: {min(fps):.1f}-{max(fps):.1f} frames/s, {min(cpu):.1f}-{max(cpu):.1f} CPU ms per frame")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))  # today's package (the baseline runs in its own process)
    raise SystemExit(main())
