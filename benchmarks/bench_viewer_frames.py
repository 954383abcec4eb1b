"""Benchmark: the 3D view's frames decoded on demand (LazyFrames) against decoding the whole
recording first (the former ``noise_frames``), on a session's first recording.

Run by hand (not a test)::

    python3 benchmarks/bench_viewer_frames.py SESSION_DIR [--frames 200]

Reported, both in the same run: seconds until the first frame can be drawn, seconds to draw
``--frames`` frames in order after it as fast as possible, the longest wait for a frame during
``--realtime`` frames of playback at the recording's frame rate (read-ahead at work), and the
Python heap the frames hold (tracemalloc peak of the decoded arrays), with their ratios.
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--frames", type=int, default=200, help="frames played after the first (default 200)")
    ap.add_argument("--realtime", type=int, default=100,
                    help="frames played at the frame rate afterwards (default 100)")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from app.viewer.frames import LazyFrames
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.session import load_session
    from rainfall_core.pipeline import frame_times_ns, noise_frames

    session = load_session(args.session)
    rec = session.recordings[0]
    cfg = DatasetConfig.from_session(session)
    frame_times_ns(session, rec, cfg)  # the index pass both need once per bag: not timed for either

    tracemalloc.start()
    t0 = time.perf_counter()
    lazy = LazyFrames.open(session, rec, cfg)
    lazy[0]
    lazy_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    for i in range(1, min(args.frames + 1, len(lazy))):
        lazy[i]
    lazy_play = time.perf_counter() - t1
    lazy_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # Real-time playback (the recording's frame rate, 1x): the longest wait for a frame.
    period = 1.0 / session.frame_rate_hz
    waits = []
    start = min(args.frames + 1, len(lazy) - 1)
    for i in range(start, min(start + args.realtime, len(lazy))):
        t = time.perf_counter()
        lazy[i]
        waits.append(time.perf_counter() - t)
        time.sleep(max(0.0, period - waits[-1]))
    del lazy

    tracemalloc.start()
    t0 = time.perf_counter()
    eager = noise_frames(session, rec, cfg)
    eager_first = time.perf_counter() - t0
    t1 = time.perf_counter()
    for i in range(1, min(args.frames + 1, len(eager))):
        eager[i]
    eager_play = time.perf_counter() - t1
    eager_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    n = len(eager)
    print(f"recording '{rec.name}': {n} frames, {sum(len(f.points) for f in eager)} noise points")
    print(f"first frame on screen: lazy {lazy_first:.3f} s, all first {eager_first:.3f} s "
          f"(x{eager_first / lazy_first:.0f})")
    print(f"{args.frames} frames of playback after it: lazy {lazy_play:.3f} s "
          f"({1e3 * lazy_play / args.frames:.1f} ms/frame), all first {eager_play:.4f} s")
    print(f"real-time playback ({args.realtime} frames at {session.frame_rate_hz:g} Hz): longest wait for a frame "
          f"{1e3 * max(waits):.1f} ms, median {1e3 * sorted(waits)[len(waits) // 2]:.2f} ms "
          f"(the frame period is {1e3 * period:.0f} ms)")
    print(f"peak heap: lazy {lazy_peak / 2**20:.1f} MiB, all first {eager_peak / 2**20:.1f} MiB "
          f"(x{eager_peak / max(lazy_peak, 1):.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
