"""A recording's frames as the viewers see them: cropped rain-noise points, streamed or by index.

Each :class:`~rainfall_core.io.bags.Frame` carries ``t_s`` (unix s) and ``points``: the noise
points of the frame after the crop box, the noise extraction and the point gate
(:mod:`rainfall_core.pipeline.noise_extraction`), the same points the features are computed
from. :func:`iter_noise_frames` streams a whole recording (bounded memory);
:func:`noise_reader` reads frames on demand through the bag's index (:func:`frame_times_ns`:
the frame times, remembered per bag version).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import BagError, DataError
from rainfall_core.io.bags import Frame, cloud_times, iter_clouds, read_cloud_at, topic_message_count
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.chunks import build_counter
from rainfall_core.pipeline.noise_extraction import noise_extractor
from rainfall_core.pipeline.sources import file_identity, source_topic
from rainfall_core.progress import ProgressArg, iter_progress


def iter_noise_frames(session: Session, recording: Recording | str, cfg: DatasetConfig, *,
                      progress: ProgressArg = False) -> Iterator[Frame]:
    """Cropped rain-noise points of each frame of ``recording``, streamed (bounded memory)."""
    rec = session.recording(recording) if isinstance(recording, str) else recording
    topic = source_topic(session, cfg.noise)
    progress = build_counter(progress, cfg, {rec.name: None})
    extract = noise_extractor(session, rec, cfg, progress=progress)
    any_points = False
    count = 0
    total = topic_message_count(rec.bag, topic) if progress else None
    for f in iter_progress(iter_clouds(rec.bag, topic, bounds=cfg.box.bounds, label_field=cfg.noise.label_field),
                           progress, f"{rec.name}: features", total):
        count += 1
        any_points |= f.message_points > 0
        yield replace(f, points=extract(f))
    if count == 0:
        raise BagError(f"{rec.bag}: topic {topic} has no messages")
    if not any_points:
        raise BagError(f"{rec.bag}: topic {topic}: all {count} clouds are empty (0 points)")


def noise_frames(session: Session, recording: Recording | str, cfg: DatasetConfig, *,
                 progress: ProgressArg = False) -> list[Frame]:
    """All frames of ``recording`` as ``Frame(t_s, points)``: the cropped noise points (for the viewer).

    Loads the whole recording: meant for short recordings. For one frame use :func:`noise_frame`.
    """
    return list(iter_noise_frames(session, recording, cfg, progress=progress))


#: Cloud times per (bag, topic, bag version), most recently used last; at most TIMES_CACHE_BAGS.
_TIMES: OrderedDict[tuple[str, str, str], np.ndarray] = OrderedDict()
_TIMES_LOCK = threading.Lock()
TIMES_CACHE_BAGS = 32


def frame_times_ns(session: Session, recording: Recording | str, cfg: DatasetConfig) -> np.ndarray:
    """(F,) int64 bag times (ns) of the frames :func:`noise_frame` reads (no decoding; one pass over
    the topic's index per bag version, remembered)."""
    rec = session.recording(recording) if isinstance(recording, str) else recording
    topic = source_topic(session, cfg.noise)
    key = (str(rec.bag), topic, json.dumps(file_identity(rec.bag)))
    with _TIMES_LOCK:
        times = _TIMES.get(key)
        if times is not None:
            _TIMES.move_to_end(key)
    if times is None:  # one pass over the topic's index per bag version, then random access
        times = cloud_times(rec.bag, topic)
        with _TIMES_LOCK:
            _TIMES[key] = times
            while len(_TIMES) > TIMES_CACHE_BAGS:  # bounded: a long-running service sees many bags
                _TIMES.popitem(last=False)
    return times


def noise_frame(session: Session, recording: Recording | str, cfg: DatasetConfig, index: int) -> Frame:
    """Frame ``index`` of ``recording`` (cropped noise points), read through the bag index."""
    return noise_reader(session, recording, cfg)(index)


def noise_reader(session: Session, recording: Recording | str, cfg: DatasetConfig) -> NoiseReader:
    """The frames of ``recording`` by index (cropped noise points, read through the bag index):
    the noise extraction is set up once (a ``background`` occupancy model, a ``map``); for
    viewers that decode frames on demand. See :class:`NoiseReader`."""
    rec = session.recording(recording) if isinstance(recording, str) else recording
    return NoiseReader(rec, source_topic(session, cfg.noise), frame_times_ns(session, rec, cfg), cfg,
                       noise_extractor(session, rec, cfg, progress=False))


class NoiseReader:
    """``reader(i)``: frame ``i`` (one random access); ``reader.block(start, stop)``: frames
    ``start..stop-1`` in one pass over the bag (one opening for all of them: playback reads ahead
    this way, since opening a large bag costs far more than decoding one frame)."""

    def __init__(self, rec: Recording, topic: str, times_ns: np.ndarray, cfg: DatasetConfig,
                 extract: Callable[[Frame], np.ndarray]) -> None:
        self.rec, self.topic, self.times_ns, self.cfg, self._extract = rec, topic, times_ns, cfg, extract

    def __len__(self) -> int:
        return len(self.times_ns)

    def _check(self, index: int) -> None:
        if not 0 <= index < len(self.times_ns):
            raise DataError(f"recording '{self.rec.name}' has frames 0..{len(self.times_ns) - 1}, not {index}")

    def __call__(self, index: int) -> Frame:
        self._check(index)
        f = read_cloud_at(self.rec.bag, self.topic, int(self.times_ns[index]), bounds=self.cfg.box.bounds,
                          label_field=self.cfg.noise.label_field)
        return replace(f, index=index, points=self._extract(f))

    def block(self, start: int, stop: int) -> list[Frame]:
        """Frames ``start..stop-1`` (clipped to the recording), decoded in one pass."""
        self._check(start)
        stop = min(int(stop), len(self.times_ns))
        t = self.times_ns
        # Bag-time bounds half a gap before each frame: exact frames, whatever the float rounding.
        lead_ns = int(np.min(np.diff(t[start:stop + 1]))) // 2 if stop - start > 1 or stop < len(t) else 0
        lead_ns = max(1, min(lead_ns, 1_000_000))
        lo = (int(t[start]) - lead_ns) / 1e9
        hi = None if stop >= len(t) else (int(t[stop]) - lead_ns) / 1e9
        frames = list(iter_clouds(self.rec.bag, self.topic, lo, hi, bounds=self.cfg.box.bounds,
                                  label_field=self.cfg.noise.label_field))
        if len(frames) != stop - start:  # messages sharing a bag time: fall back to one by one
            return [self(i) for i in range(start, stop)]
        return [replace(f, index=start + k, points=self._extract(f)) for k, f in enumerate(frames)]
