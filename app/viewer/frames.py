"""The frames of one recording for the viewer, decoded on demand.

:class:`LazyFrames` is a sequence of :class:`rainfall_core.io.bags.Frame` (cropped rain-noise
points) over a recording: opening it costs one pass over the bag's index (the frame times, no
decoding); ``frames[i]`` decodes message ``i`` through the bag index and keeps the most recent
``max_cached`` decoded frames (LRU), so memory stays bounded however long the recording is and
the first frame is on screen without waiting for the whole recording.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence

import numpy as np

from rainfall_core.io.bags import Frame

#: Decoded frames kept per recording (a VLS-128 noise-only frame is a few kB to ~1 MB); more than
#: the longest accumulation (colouring.MAX_ACCUMULATE) plus one read-ahead block.
MAX_CACHED_FRAMES = 96
#: Decoded frames kept of a recording the views share (InspectorViewer.frames_of): room for the
#: blocks of several views watching different minutes, fewer than their own caches held.
SHARED_CACHED_FRAMES = 4 * MAX_CACHED_FRAMES
#: Frames decoded together on a miss (one bag opening for all: it costs ~0.2 s on a large bag, and
#: with eight views playing the openings were a fifth of the server's CPU at 16 frames a block).
READ_AHEAD_FRAMES = 32


class LazyFrames(Sequence):
    """Frames of one recording, decoded when asked for.

    Args:
        read: ``index -> Frame`` (e.g. :func:`rainfall_core.pipeline.noise_reader`).
        bag_times_ns: (F,) int64 bag times of the frames (their order).
        max_cached: most decoded frames kept.
        stream: optionally, all frames in order in one pass (iterating uses it: one bag opening
            instead of one per frame; the streamed frames are not cached).
        read_block: optionally ``(start, stop) -> frames start..stop-1`` in one pass: a miss then
            decodes the aligned block of ``block`` frames around it (playback reads ahead).
    """

    def __init__(self, read: Callable[[int], Frame], bag_times_ns: np.ndarray, *,
                 max_cached: int = MAX_CACHED_FRAMES, stream: Callable[[], Iterator[Frame]] | None = None,
                 read_block: Callable[[int, int], list[Frame]] | None = None,
                 block: int = READ_AHEAD_FRAMES) -> None:
        self._read = read
        self._read_block = read_block
        self.block = max(1, int(block))
        self._stream = stream
        self.bag_times_ns = np.asarray(bag_times_ns, dtype=np.int64)
        #: (F,) frame times, s: bag times until :meth:`set_times` gives the header stamps.
        self.t_s = self.bag_times_ns / 1e9
        self.max_cached = int(max_cached)
        self._cache: OrderedDict[int, Frame] = OrderedDict()
        self._lock = threading.Lock()
        self._prefetching: dict[int, threading.Event] = {}
        #: Frames decoded so far (for tests and the benchmark).
        self.decoded = 0

    @classmethod
    def open(cls, session, recording, cfg, *, max_cached: int = MAX_CACHED_FRAMES) -> LazyFrames:
        """The frames of ``recording`` of ``session`` under the dataset config ``cfg``."""
        from rainfall_core.pipeline import frame_times_ns, iter_noise_frames, noise_reader

        reader = noise_reader(session, recording, cfg)
        return cls(reader, frame_times_ns(session, recording, cfg), max_cached=max_cached,
                   stream=lambda: iter_noise_frames(session, recording, cfg), read_block=reader.block)

    def set_times(self, t_s: np.ndarray) -> None:
        """Use these (F,) frame times (the header stamps of the frame table) from now on."""
        t = np.asarray(t_s, dtype=float)
        if t.shape == self.t_s.shape:
            self.t_s = t

    def __len__(self) -> int:
        return len(self.bag_times_ns)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} of {n}")
        with self._lock:
            f = self._cache.get(i)
            if f is not None:
                self._cache.move_to_end(i)
        if f is not None:
            self._prefetch_after(i)
            return f
        # Outside the lock: decoding may take a while.
        if self._read_block is not None and self.block > 1:
            start = (i // self.block) * self.block
            with self._lock:
                ahead = self._prefetching.get(start)
            if ahead is not None and ahead.wait(30):  # being read ahead: wait for it, do not read it twice
                with self._lock:
                    f = self._cache.get(i)
                if f is not None:
                    return f
            decoded = dict(zip(range(start, start + self.block), self._read_block(start, start + self.block)))
        else:
            decoded = {i: self._read(i)}
        with self._lock:
            for j, frame in decoded.items():
                self._cache[j] = frame
                self._cache.move_to_end(j)
            self._cache.move_to_end(i)
            self.decoded += len(decoded)
            while len(self._cache) > self.max_cached:
                self._cache.popitem(last=False)
        return decoded[i]

    def _prefetch_after(self, i: int) -> None:
        """Past the middle of a block, decode the next one on a thread: playback never waits for
        a bag opening."""
        read_block = self._read_block
        if read_block is None or self.block <= 1 or i % self.block < self.block // 2:
            return
        nxt = (i // self.block + 1) * self.block
        with self._lock:
            if nxt >= len(self) or nxt in self._cache or nxt in self._prefetching:
                return
            done = self._prefetching[nxt] = threading.Event()

        def run() -> None:
            try:
                frames = read_block(nxt, nxt + self.block)
                with self._lock:
                    for k, frame in enumerate(frames):
                        self._cache.setdefault(nxt + k, frame)
                    self.decoded += len(frames)
                    while len(self._cache) > self.max_cached:
                        self._cache.popitem(last=False)
            except Exception:  # noqa: BLE001 - a failed read-ahead is read again (and reported) on demand
                pass
            finally:
                with self._lock:
                    self._prefetching.pop(nxt, None)
                done.set()

        threading.Thread(target=run, name="rainfall-frames-ahead", daemon=True).start()

    def __iter__(self) -> Iterator[Frame]:
        if self._stream is not None:
            yield from self._stream()
            return
        for i in range(len(self)):
            yield self[i]

    @property
    def cached(self) -> int:
        """Decoded frames held now."""
        with self._lock:
            return len(self._cache)
