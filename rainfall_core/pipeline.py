"""From a session (bags + disdrometer + manifest) to the regression problem file.

Flow per recording: decode each PointCloud2 of the noise (or raw) topic, cropping while decoding
-> rain-noise extraction -> per-frame features (each frame once) -> frame table, cached on disk
-> ground truth at the frame times -> windows (mean/std over J frames) split into training and
validation windows.

A problem file uses only the frames inside the ground truth's kept ranges (:func:`kept_ranges`):
:func:`build_problem` reads the others but neither decodes nor featurizes them; a whole-recording
table (:func:`frame_table`, the inspector's) has every frame. The work is cut into time chunks of
the recordings (:func:`chunk_bounds`, :func:`featurize_chunk`) run by local processes, or on a
Dask distributed cluster when given a scheduler address; results are identical to a serial run
because the chunks cover every message exactly once and are joined in bag order.

Frame-table cache: ``<user cache>/frames/<recording>-<hash>.npz`` (checksummed; a damaged entry
is removed and rebuilt, :mod:`rainfall_core.cachefile`), the hash covering the bag's
identity (path, file sizes and modification times), the topic, the crop box, the noise settings
(and map file and pose topic for ``map``), the feature names, the MST normalizer version and, for
a table of the kept frames only, the kept ranges. Changing the sampling duration or step never
recomputes frame features.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.cachefile import cache_root, discard, load_arrays, store_arrays
from rainfall_core.dataset import FEATURE_KEYS, DatasetConfig  # noqa: F401  (re-exported: the pipeline's input)
from rainfall_core.errors import BagError, ConfigError, DataError
from rainfall_core.features.frame import frame_features
from rainfall_core.features.normalizer import SEED as MST_SEED
from rainfall_core.features.normalizer import TABLE_VERSION as MST_VERSION
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.features.windows import Windows, compute_windows, mean_over_windows
from rainfall_core.io.bags import (
    Frame,
    ReadLoss,
    iter_clouds,
    read_float_topic,
    read_poses,
    topic_message_count,
    verify_bag,
)
from rainfall_core.io.disdrometer import read_disdrometer_csv
from rainfall_core.io.poses import PoseTrack
from rainfall_core.io.session import Recording, Session
from rainfall_core.preprocess.exclusion import PointGate
from rainfall_core.preprocess.ground_truth import centre_readings, filter_ground_truth
from rainfall_core.preprocess.noise import BackgroundModel, MapFilter, NoiseSettings, extract_label, load_map_cloud
from rainfall_core.problem import RegressionProblem, make_problem
from rainfall_core.progress import FrameCounter, ProgressArg, counter_of
from rainfall_core.workers import cap_workers

CACHE_VERSION = 1
SPLIT_TRAIN, SPLIT_VAL = 0, 1
#: Time chunks per worker process when recordings are split across workers: several, because
#: the cost per frame follows the rain rate along a recording, and workers that finish their
#: cheap chunks early take the next ones.
CHUNKS_PER_WORKER = 8
#: No smaller chunks than this many frames (each chunk opens the bag: ~30 ms).
MIN_FRAMES_PER_CHUNK = 250
#: Without an explicit worker count, one more worker process per this many frames to featurize
#: (about 1.5 s of work at ~1 ms per frame), up to the CPU count.
MIN_FRAMES_PER_WORKER = 1500

# ---------------------------------------------------------------------------------- frame table

@dataclass(frozen=True, eq=False)
class FrameTable:
    """Per-frame features and ground truth of one recording.

    Attributes:
        recording: recording name.
        t_s: (F,) frame times (unix s).
        values: (F, K) per-frame features, columns ``names``.
        names: per-frame feature names.
        rate_mmh: (F,) ground truth at each frame (0 where not valid).
        valid: (F,) frame lies in a kept part of a segment.
        segment: (F,) index of the kept segment piece, -1 outside.
        split: (F,) 0 training, 1 validation.
        n_points: (F,) noise points per frame after cropping and extraction.
        truth_mmh: (F,) true rain rate in the lidar's volume at each frame (the session's truth
            table, ``[truth]``), or None.
    """

    recording: str
    t_s: np.ndarray
    values: np.ndarray
    names: tuple[str, ...]
    rate_mmh: np.ndarray
    valid: np.ndarray
    segment: np.ndarray
    split: np.ndarray
    n_points: np.ndarray
    truth_mmh: np.ndarray | None = None


def _source_topic(session: Session, noise: NoiseSettings) -> str:
    if noise.mode == "none":
        return session.topics.noise or session.topics.cloud
    return session.topics.cloud


def _file_identity(path: Path) -> list:
    if path.is_file():
        files = [path]
    else:
        files = sorted(p for p in path.rglob("*") if p.is_file())
    out = []
    for f in files:
        st = f.stat()
        out.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    return out


def _cache_key(session: Session, rec: Recording, cfg: DatasetConfig,
               keep: Sequence[tuple[float, float]] | None = None) -> str:
    noise = cfg.noise
    ident: dict[str, Any] = {
        "version": CACHE_VERSION, "bag": _file_identity(rec.bag), "topic": _source_topic(session, noise),
        "box": [cfg.box.size_m, cfg.box.z_min_m, cfg.box.z_max_m], "noise": noise.key,
        "features": list(cfg.frame_features), "mst": [MST_VERSION, MST_SEED],
    }
    if cfg.gate.active:  # only then: the tables of ungated settings keep their keys
        ident["gate"] = cfg.gate.key
    if noise.mode == "map":
        ident["map"] = _file_identity(session.map_file) if session.map_file else None
        ident["poses"] = session.topics.odometry
    if noise.mode == "background":
        ident["platform"] = rec.platform
    if keep is not None:  # a table of only the frames in these ranges
        ident["kept"] = [[repr(float(a)), repr(float(b))] for a, b in keep]
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]


def _cache_path(session: Session, rec: Recording, cfg: DatasetConfig, kind: str = "frames",
                keep: Sequence[tuple[float, float]] | None = None) -> Path:
    root = cfg.cache_dir if cfg.cache_dir is not None else cache_root()
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in rec.name)
    return root / kind / f"{safe}-{_cache_key(session, rec, cfg, keep)}.npz"


def _noise_extractor(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
                     background_loss: ReadLoss | None = None) -> Callable[[Frame], np.ndarray]:
    """A function frame -> its rain-noise points (the frame is already cropped), then the point
    gate (exclusion boxes, intensity range) applied."""
    extract = _mode_extractor(session, rec, cfg, progress=progress, background_loss=background_loss)
    if not cfg.gate.active:
        return extract
    gate = cfg.gate
    return lambda f: gate.apply(extract(f))


def _mode_extractor(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
                    background_loss: ReadLoss | None = None) -> Callable[[Frame], np.ndarray]:
    """A function frame -> its rain-noise points by the noise mode (the frame is already cropped).

    ``background_loss``: receives what the ``background`` mode's occupancy pass could not read
    (under ``cfg.allow_partial``; otherwise a damaged bag raises there).
    """
    noise = cfg.noise
    where = f"recording '{rec.name}' ({rec.bag})"
    if noise.mode == "none":
        return lambda f: f.points
    if noise.mode == "label":
        return lambda f: extract_label(f.points, noise.rain_labels,
                                       where=f"{rec.bag} topic {session.topics.cloud} message #{f.index}")
    if noise.mode == "background":
        if rec.platform != "stationary":
            raise ConfigError(f"{where}: noise mode 'background' needs a stationary platform; this recording "
                              f"is '{rec.platform}' (use 'map', 'label' or 'none')")
        model = _background_model(session, rec, cfg, progress=progress)
        if background_loss is not None and model.lost:
            background_loss.lost += model.lost
            background_loss.notes.extend(f"background occupancy pass: {n}" for n in model.loss_notes)
        return lambda f: model.remove(f.points)
    # map
    if session.map_file is None:
        raise ConfigError(f"{session.manifest_path}: noise mode 'map' needs a static map cloud "
                          "('map = \"file.npy\"' in the manifest)")
    if session.topics.odometry:
        poses = read_poses(rec.bag, session.topics.odometry)
    elif rec.platform == "stationary":
        poses = PoseTrack.identity()
    else:
        raise ConfigError(f"{where}: noise mode 'map' on a moving platform needs [topics].odometry "
                          "(nav_msgs/Odometry, PoseStamped or tf)")
    filt = MapFilter(load_map_cloud(session.map_file), noise.map_distance_m, poses)
    return lambda f: filt.remove(f.points, f.t_s)


def _background_model(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
                      workers: int = 1) -> BackgroundModel:
    """Occupancy pass over the recording (cached on disk like frame tables).

    A damaged bag stops the pass (bag, topic, position) unless ``cfg.allow_partial``: then the
    messages that cannot be read are skipped and counted in the model's ``lost``/``loss_notes``.
    Such a model is cached with its loss (so that parallel chunks share one pass and report it)
    but serves only tolerant runs: a strict run reads the bag again and stops at the damage.
    ``workers`` > 1: the pass runs in time chunks on that many processes (occupancy counts add
    up), as the features do.
    """
    noise, box = cfg.noise, cfg.box
    path = _cache_path(session, rec, cfg, kind="background")
    hit = load_arrays(path, ("static", "frames", "lost", "loss_notes")) if cfg.cache else None
    if hit is not None and (cfg.allow_partial or int(hit["lost"]) == 0):
        try:
            model = BackgroundModel.from_static(box, noise.voxel_m, noise.static_fraction, hit["static"],
                                                int(hit["frames"]), int(hit["lost"]),
                                                tuple(str(n) for n in np.atleast_1d(hit["loss_notes"])))
            if model.static is not None and model.static.shape == (model.grid.size,):
                return model
        except (ValueError, TypeError):
            pass
        discard(path)  # intact but not this model's shape: rebuilt below
    model = BackgroundModel(box, noise.voxel_m, noise.static_fraction)
    if workers > 1:
        parts = _occupancy_in_chunks(session, rec, cfg, workers, progress=progress)
    else:
        parts = [occupancy_chunk(session, rec.name, cfg, progress=progress)]
    for part in parts:
        model.counts += part["counts"]
        model.frames += part["frames"]
        model.lost += part["lost"]
    if model.frames == 0:
        raise BagError(f"{rec.bag}: topic {session.topics.cloud} has no messages")
    model.finish()
    model.loss_notes = tuple(n for part in parts for n in part["notes"])
    if cfg.cache and model.static is not None:  # finish() sets it
        store_arrays(path, {"static": model.static, "frames": np.int64(model.frames),
                            "lost": np.int64(model.lost), "loss_notes": np.asarray(model.loss_notes, dtype=str)})
    return model


def occupancy_chunk(session: Session, recording: str, cfg: DatasetConfig, start_s: float | None = None,
                    stop_s: float | None = None, *, progress: ProgressArg = False) -> dict[str, Any]:
    """Voxel occupancy counts of the cloud messages with bag time in ``[start_s, stop_s)``:
    ``{"counts" (V,) int32, "frames", "lost", "notes"}`` (a process task of the occupancy pass)."""
    rec = session.recording(recording)
    noise, box = cfg.noise, cfg.box
    part = BackgroundModel(box, noise.voxel_m, noise.static_fraction)
    loss = ReadLoss() if cfg.allow_partial else None
    total = topic_message_count(rec.bag, session.topics.cloud) if progress and start_s is None else None
    for f in _progress(iter_clouds(rec.bag, session.topics.cloud, start_s, stop_s, bounds=box.bounds,
                                   label_field=noise.label_field, loss=loss),
                       progress, f"{rec.name}: background", total):
        part.add(f.points)
    return {"counts": part.counts, "frames": part.frames, "lost": loss.lost if loss else 0,
            "notes": list(loss.notes) if loss else []}


def _occupancy_in_chunks(session: Session, rec: Recording, cfg: DatasetConfig, workers: int, *,
                         progress: ProgressArg) -> list[dict[str, Any]]:
    from rainfall_core.io.bags import bag_time_span_s
    from rainfall_core.workers import process_pool

    n = max(1, min(CHUNKS_PER_WORKER * workers, int(topic_message_count(rec.bag, session.topics.cloud)
                                                     // MIN_FRAMES_PER_CHUNK)))
    edges = [None, *chunk_bounds([bag_time_span_s(rec.bag)], n), None]
    bar = _bar(len(edges) - 1, progress, f"{rec.name}: background")
    try:
        with process_pool(min(workers, len(edges) - 1)) as pool:
            futures = [pool.submit(occupancy_chunk, session, rec.name, cfg, edges[i], edges[i + 1])
                       for i in range(len(edges) - 1)]
            out = []
            for fut in futures:
                out.append(fut.result())
                if bar is not None:
                    bar.update(1)
                if isinstance(progress, FrameCounter):  # a chunk's frames of the occupancy pass
                    progress.tick(int(out[-1]["frames"]), f"{rec.name}: background", force=True)
            return out
    finally:
        if bar is not None:
            bar.close()


def _progress(it: Iterator[Frame], enabled: ProgressArg, desc: str, total: int | None = None) -> Iterator[Frame]:
    """``it`` with progress: a tqdm bar (``enabled`` True), reports to a callback or a
    :class:`~rainfall_core.progress.FrameCounter` (``desc`` the stage), or nothing. A bare
    callback gets ``total`` as its total; a counter passed down knows its total already."""
    counter = counter_of(enabled)
    if counter is not None:
        if counter is not enabled and total:
            counter.add_total(total)
        yield from counter.wrap(it, desc)
        return
    if not enabled:
        yield from it
        return
    from tqdm import tqdm

    with tqdm(it, desc=desc, unit="frame", total=total, file=sys.stderr, dynamic_ncols=True, leave=False) as bar:
        yield from bar


def iter_noise_frames(session: Session, recording: Recording | str, cfg: DatasetConfig, *,
                      progress: ProgressArg = False) -> Iterator[Frame]:
    """Cropped rain-noise points of each frame of ``recording``, streamed (bounded memory)."""
    rec = session.recording(recording) if isinstance(recording, str) else recording
    topic = _source_topic(session, cfg.noise)
    progress = _counted(progress, cfg, {rec.name: None})
    extract = _noise_extractor(session, rec, cfg, progress=progress)
    any_points = False
    count = 0
    total = topic_message_count(rec.bag, topic) if progress else None
    for f in _progress(iter_clouds(rec.bag, topic, bounds=cfg.box.bounds, label_field=cfg.noise.label_field),
                       progress, f"{rec.name}: features", total):
        count += 1
        any_points |= f.message_points > 0
        yield replace(f, points=extract(f))
    if count == 0:
        raise BagError(f"{rec.bag}: topic {topic} has no messages")
    if not any_points:
        raise BagError(f"{rec.bag}: topic {topic}: all {count} clouds are empty (0 points)")


def _counted(progress: ProgressArg, cfg: DatasetConfig,
             recordings: Mapping[str, Sequence[tuple[float, float]] | None]) -> ProgressArg:
    """A callback ``progress`` as a :class:`~rainfall_core.progress.FrameCounter` whose total is
    every frame the passes over ``recordings`` (name -> the kept ranges to featurize, None: every
    frame) work on: the frames featurized, and every frame of the background pass unless it is
    cached. One bar and one time left for the whole build; anything else is returned as it is."""
    counter = counter_of(progress)
    if counter is None or counter is progress:
        return progress
    session = cfg.session
    for name, keep in recordings.items():
        rec = session.recording(name)
        counter.add_total(int(round(_frames_to_featurize(cfg, name, keep))))
        if cfg.noise.mode == "background" and not (
                cfg.cache and _cache_path(session, rec, cfg, kind="background").is_file()):
            counter.add_total(topic_message_count(rec.bag, _source_topic(session, cfg.noise)))
    return counter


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
    from rainfall_core.io.bags import cloud_times

    rec = session.recording(recording) if isinstance(recording, str) else recording
    topic = _source_topic(session, cfg.noise)
    key = (str(rec.bag), topic, json.dumps(_file_identity(rec.bag)))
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
    return NoiseReader(rec, _source_topic(session, cfg.noise), frame_times_ns(session, rec, cfg), cfg,
                       _noise_extractor(session, rec, cfg, progress=False))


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
        from rainfall_core.io.bags import read_cloud_at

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


def _selector(keep: Sequence[tuple[float, float]]) -> Callable[[float], bool]:
    """t_s -> inside one of the closed ranges ``keep`` (the rule of ``GroundTruth.at``)."""
    ranges = [(float(a), float(b)) for a, b in keep]
    return lambda t: any(a <= t <= b for a, b in ranges)


def featurize_chunk(session: Session, recording: str, cfg: DatasetConfig, start_s: float | None = None,
                    stop_s: float | None = None, keep: Sequence[tuple[float, float]] | None = None, *,
                    progress: ProgressArg = False) -> dict[str, Any]:
    """Per-frame features of the messages of one recording with bag time in ``[start_s, stop_s)``.

    Frames whose time lies outside every range of ``keep`` (if given) are read but neither
    decoded nor featurized. A plain function of picklable arguments (a process or Dask task).

    Returns:
        ``{"t_s" (F,), "values" (F, K), "n_points" (F,)}`` of the featurized frames in bag
        order, plus ``"messages"`` (messages read), ``"nonempty"`` (any message with points),
        ``"lost"`` (messages of a damaged bag skipped under ``cfg.allow_partial``; otherwise such
        a bag raises) and ``"loss_notes"`` (where); ``"background_lost"`` and
        ``"background_notes"``: the same for the ``background`` mode's occupancy pass over the
        whole recording (every chunk of a recording reports the same pass).
    """
    rec = session.recording(recording)
    topic = _source_topic(session, cfg.noise)
    background_loss = ReadLoss()
    extract = _noise_extractor(session, rec, cfg, progress=progress, background_loss=background_loss)
    normalizer = MstNormalizer.for_box(cfg.box)
    select = None if keep is None else _selector(keep)
    loss = ReadLoss() if cfg.allow_partial else None
    ts, rows, counts = [], [], []
    messages, nonempty = 0, False
    total = topic_message_count(rec.bag, topic) if progress and start_s is None and stop_s is None else None
    frames = iter_clouds(rec.bag, topic, start_s, stop_s, bounds=cfg.box.bounds, label_field=cfg.noise.label_field,
                         select=select, loss=loss)
    # A build's counter (``_counted``) counts the frames featurized: those outside ``keep`` come
    # undecoded at almost no cost, and counting them would make the time left far too short.
    counter = progress if isinstance(progress, FrameCounter) else None
    stage = f"{rec.name}: features"
    for f in (frames if counter is not None else _progress(frames, progress, stage, total)):
        messages += 1
        nonempty |= f.message_points > 0
        if f.points is None:
            continue
        points = extract(f)
        ts.append(f.t_s)
        rows.append(frame_features(points, cfg.box, normalizer, cfg.frame_features))
        counts.append(len(points))
        if counter is not None:
            counter.tick(1, stage)
    return {"t_s": np.asarray(ts, dtype=np.float64),
            "values": np.asarray(rows, dtype=np.float64).reshape(len(ts), len(cfg.frame_features)),
            "n_points": np.asarray(counts, dtype=np.int64), "messages": messages, "nonempty": nonempty,
            "lost": loss.lost if loss else 0, "loss_notes": list(loss.notes) if loss else [],
            "background_lost": background_loss.lost, "background_notes": list(background_loss.notes)}


def _assemble(session: Session, recording: str, cfg: DatasetConfig, chunks: Sequence[dict[str, Any]]
              ) -> dict[str, np.ndarray]:
    """One recording's frame features from its chunks (in bag-time order): exactly what one pass gives."""
    rec = session.recording(recording)
    topic = _source_topic(session, cfg.noise)
    messages = sum(c["messages"] for c in chunks)
    if messages == 0:
        raise BagError(f"{rec.bag}: topic {topic} has no messages")
    if not any(c["nonempty"] for c in chunks):
        raise BagError(f"{rec.bag}: topic {topic}: all {messages} clouds are empty (0 points)")
    t = np.concatenate([c["t_s"] for c in chunks])
    values = np.concatenate([c["values"] for c in chunks])
    counts = np.concatenate([c["n_points"] for c in chunks])
    order = np.argsort(t, kind="stable")  # bag order is log time; features are indexed by stamp time
    out: dict[str, Any] = {"t_s": t[order], "values": values[order], "n_points": counts[order]}
    lost = sum(int(c.get("lost", 0)) for c in chunks)
    # One occupancy pass per recording, shared by its chunks: counted once, not per chunk.
    first_bg = max(chunks, key=lambda c: int(c.get("background_lost", 0)))
    background_lost = int(first_bg.get("background_lost", 0))
    if lost or background_lost:  # only under cfg.allow_partial; kept out of the cache (see _store)
        out["lost"] = np.int64(lost)
        out["messages"] = np.int64(messages)
        out["loss_notes"] = np.asarray([n for c in chunks for n in c.get("loss_notes", [])]
                                       + list(first_bg.get("background_notes", [])), dtype=str)
        out["background_lost"] = np.int64(background_lost)
    return out


def compute_frame_features(session: Session, recording: str, cfg: DatasetConfig, *,
                           progress: ProgressArg = False, keep: Sequence[tuple[float, float]] | None = None
                           ) -> dict[str, np.ndarray]:
    """Per-frame features of one recording in one pass, uncached: ``{"t_s", "values", "n_points"}``.

    ``keep``: only the frames inside these closed time ranges (unix s), e.g.
    :func:`kept_ranges`. A plain function of picklable arguments.
    """
    chunk = featurize_chunk(session, recording, cfg, keep=keep, progress=progress)
    return _assemble(session, recording, cfg, [chunk])


def kept_ranges(session: Session, rec: Recording) -> list[tuple[float, float]]:
    """The time ranges (unix s, closed) of ``rec`` with ground truth: the only frames a problem uses."""
    gt_t, gt_r, source = ground_truth_for(session, rec)
    return filter_ground_truth(gt_t, gt_r, session.segments_of(rec.name), where=source).kept_ranges_s


def chunk_bounds(spans: Sequence[tuple[float, float]], n: int) -> list[float]:
    """``n - 1`` increasing times that cut the union of ``spans`` (s) into ``n`` parts of equal length.

    Chunk k is then ``[bounds[k-1], bounds[k])`` in bag time, the first and last open-ended, so
    every message falls in exactly one chunk whatever the bounds.
    """
    spans = sorted((float(a), float(b)) for a, b in spans if b > a)
    total = sum(b - a for a, b in spans)
    if n <= 1 or total <= 0:
        return []
    out: list[float] = []
    done = 0.0
    for a, b in spans:
        while len(out) < n - 1 and done + (b - a) >= total * (len(out) + 1) / n:
            out.append(a + total * (len(out) + 1) / n - done)
        done += b - a
    return sorted(set(out))


def _load_cached(path: Path, n_features: int) -> dict[str, np.ndarray] | None:
    """A frame-table cache entry, or None (missing, or damaged: then removed, see cachefile)."""
    out = load_arrays(path, ("t_s", "values", "n_points"))
    if out is None:
        return None
    F = len(out["t_s"])
    if out["t_s"].ndim != 1 or out["values"].shape != (F, n_features) or out["n_points"].shape != (F,):
        discard(path)
        return None
    return out


def problem_frame_features(cfg: DatasetConfig, recording: str, *, progress: ProgressArg = False
                           ) -> tuple[dict[str, np.ndarray], bool]:
    """Per-frame features of the frames of one recording a problem file uses (those in the kept
    ranges: :func:`build_problem` featurizes no other), through the disk cache, in this process.

    Returns:
        ``({"t_s", "values", "n_points"}, cache_hit)``: ``cache_hit`` is True when the table
        came from the disk cache (nothing was featurized), so callers never guess it from speed.
    """
    hits: set[str] = set()
    arrays = _compute_all(cfg, progress=progress, scheduler=None, workers=1, kept_only=True, names=(recording,),
                          hits=hits)
    return arrays[recording], recording in hits


def _store(path: Path, arrays: dict[str, np.ndarray]) -> None:
    if "lost" in arrays:  # a table with messages missing must not serve a later (strict) run
        return
    store_arrays(path, arrays)  # with its checksum; a read-only cache only costs time


def ground_truth_for(session: Session, rec: Recording) -> tuple[np.ndarray, np.ndarray, str]:
    """(t_s, rate_mmh, source name) of the disdrometer for ``rec``: the CSV if given, else the topic;
    each reading's time centred on the interval it integrates (the manifest's ``[disdrometer]
    stamp`` and ``interval_s``, :func:`~rainfall_core.preprocess.ground_truth.centre_readings`)."""
    t, r, source = _raw_ground_truth(session, rec)
    d = session.disdrometer
    return centre_readings(t, d.stamp, d.interval_s), r, source


def _raw_ground_truth(session: Session, rec: Recording) -> tuple[np.ndarray, np.ndarray, str]:
    d = session.disdrometer
    if d.csv is not None:
        t, r = read_disdrometer_csv(d.csv, d.time_column, d.rate_column)
        return t, r, str(d.csv)
    topic = session.topics.disdrometer
    if topic is None:  # the manifest check demands a CSV or a topic
        raise ConfigError(f"{session.manifest_path}: no disdrometer log: give [disdrometer].csv or "
                          "[topics].disdrometer")
    t, r = read_float_topic(rec.bag, topic)
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise BagError(f"{rec.bag}: topic {session.topics.disdrometer} message #{k}: time does not increase "
                       "(duplicate or unsorted disdrometer messages)")
    return t, r, f"{rec.bag} topic {session.topics.disdrometer}"


def _table(session: Session, rec: Recording, cfg: DatasetConfig, arrays: dict[str, np.ndarray]) -> FrameTable:
    t = arrays["t_s"]
    gt_t, gt_r, source = ground_truth_for(session, rec)
    segments = session.segments_of(rec.name)
    gt = filter_ground_truth(gt_t, gt_r, segments, where=source)
    rate, valid = gt.at(t)
    if not valid.any():
        ranges = ", ".join(f"{a:.1f}..{b:.1f}" for a, b in gt.kept_ranges_s)
        span = f"{t[0]:.1f}..{t[-1]:.1f} s" if len(t) else "no frames"
        raise DataError(f"{source}: no time overlap with the lidar frames of recording '{rec.name}' "
                        f"(frames {span}; ground truth kept for {ranges} s)")
    split = np.zeros(len(t), np.int64)
    for v in session.validation_of(rec.name):
        split[(t >= v.start_s) & (t <= v.end_s)] = SPLIT_VAL
    truth = None
    if session.truth_csv is not None:
        from rainfall_core.io.truth import truth_at

        truth = truth_at(session.truth_csv, t, recording=rec.name)
    return FrameTable(recording=rec.name, t_s=t, values=arrays["values"], names=cfg.frame_features,
                      rate_mmh=rate, valid=valid, segment=gt.segment_index(t), split=split,
                      n_points=arrays["n_points"], truth_mmh=truth)


def frame_table(session: Session, recording: Recording | str, cfg: DatasetConfig, *,
                progress: ProgressArg = False, workers: int | None = None) -> FrameTable:
    """The frame table of every frame of one recording (from the disk cache when possible,
    else computed in time chunks on ``workers`` processes, by default as many as pay off)."""
    rec = session.recording(recording) if isinstance(recording, str) else recording
    arrays = _compute_all(cfg, progress=progress, scheduler=None, workers=workers, names=(rec.name,))
    return _table(session, rec, cfg, arrays[rec.name])


# ------------------------------------------------------------------------------------- windows

def table_windows(table: FrameTable, cfg: DatasetConfig, *, kept_only: bool = True) -> Windows:
    """The windows of one recording's frame table: the rule of every problem file and of the inspector.

    A window lies inside one group, ``segment * 2 + split`` (one kept constant-rate piece of a
    segment, training or validation: no window spans both), and never across a gap in time of
    more than 1.5 frame intervals (a frame lost in the bag).

    Args:
        table: the recording's frame table (all frames, or only the kept ones).
        kept_only: only the windows of kept frames (those with ground truth), as in
            :func:`build_problem`. With False, also the windows outside the kept pieces (each
            lies wholly outside them, the groups break at their edges), whose target is NaN:
            the inspector's timeline. The windows inside the kept pieces are the same either way.
    Returns:
        :class:`~rainfall_core.features.windows.Windows`; ``group`` >= 0 for kept windows
        (``group // 2`` the kept piece, ``group % 2`` the split).
    """
    group = table.segment * 2 + table.split
    target = np.where(table.valid, table.rate_mmh, np.nan if kept_only else 0.0)
    w = compute_windows(table.values, table.t_s, target, frames_per_window=cfg.frames_per_window,
                        step_frames=cfg.step_frames, group=group, max_gap_s=1.5 / cfg.session.frame_rate_hz)
    if not kept_only:  # a window outside the kept pieces has no target
        w = replace(w, y=np.where(w.group >= 0, w.y, np.nan))
    return w


# ------------------------------------------------------------------------------------- problem

@dataclass(frozen=True)
class _Task:
    """One time chunk of one recording: the arguments of :func:`featurize_chunk`."""

    recording: str
    start_s: float | None
    stop_s: float | None
    keep: tuple[tuple[float, float], ...] | None


def _plan_chunks(cfg: DatasetConfig, todo: dict[str, list[tuple[float, float]] | None], n_workers: int
                 ) -> list[_Task]:
    """Split the recordings into time chunks, each recording in proportion to its frames to
    featurize: up to ``CHUNKS_PER_WORKER`` per worker (a recording's rain, and so the cost per
    frame, changes along it; many chunks handed out as workers free up even that out), none
    smaller than ``MIN_FRAMES_PER_CHUNK`` (opening the bag costs ~30 ms per chunk)."""
    from rainfall_core.io.bags import bag_time_span_s

    session = cfg.session
    spans, frames = {}, {}
    for name, keep in todo.items():
        rec = session.recording(name)
        # A background model built inside every worker would cost a whole pass each: only split
        # when it can be built once here and shared through the cache.
        if n_workers > 1 and (cfg.noise.mode != "background" or cfg.cache):
            spans[name] = list(keep) if keep is not None else [bag_time_span_s(rec.bag)]
            frames[name] = _frames_to_featurize(cfg, name, keep)
    total = sum(frames.values())
    n_total = min(CHUNKS_PER_WORKER * n_workers, max(n_workers, int(total // MIN_FRAMES_PER_CHUNK)))
    tasks: list[_Task] = []
    for name, keep in todo.items():
        n = max(1, round(n_total * frames[name] / total)) if frames.get(name) else 1
        cuts = chunk_bounds(spans[name], n) if n > 1 else []
        edges = [None, *cuts, None]
        k = tuple(keep) if keep is not None else None
        tasks.extend(_Task(name, edges[i], edges[i + 1], k) for i in range(len(edges) - 1))
    return tasks


def _frames_to_featurize(cfg: DatasetConfig, name: str, keep: Sequence[tuple[float, float]] | None) -> float:
    """About how many frames of recording ``name`` need features (all, or those in ``keep``)."""
    from rainfall_core.io.bags import bag_time_span_s

    rec = cfg.session.recording(name)
    count = float(topic_message_count(rec.bag, _source_topic(cfg.session, cfg.noise)))
    if keep is not None:
        a, b = bag_time_span_s(rec.bag)
        count *= min(1.0, sum(e - s for s, e in keep) / (b - a)) if b > a else 1.0
    return count


def _default_workers(cfg: DatasetConfig, todo: dict[str, list[tuple[float, float]] | None]) -> int:
    """One process per CPU, but only as many as the frames to featurize keep busy: a spawned
    worker costs about half a second to start (imports, compiled kernels), which a short
    recording does not pay back."""
    frames = sum(_frames_to_featurize(cfg, name, keep) for name, keep in todo.items())
    return int(max(1, min(os.cpu_count() or 1, frames // MIN_FRAMES_PER_WORKER)))


def _compute_all(cfg: DatasetConfig, *, progress: ProgressArg, scheduler: Any, workers: int | None,
                 kept_only: bool = False, names: Sequence[str] | None = None, hits: set[str] | None = None
                 ) -> dict[str, dict[str, np.ndarray]]:
    """Frame features of every selected recording (or of ``names``): cache hits first, the rest in parallel.

    ``kept_only``: only the frames in the ground truth's kept ranges are needed (a problem file):
    a cached table of all frames still serves, otherwise only the kept frames are computed and
    cached as a table of their own. The work is split into time chunks, so that even a single
    recording keeps every worker busy; the assembled tables equal one serial pass. ``hits``
    receives the names of the recordings served by the disk cache.
    """
    session = cfg.session
    out: dict[str, dict[str, np.ndarray]] = {}
    todo: dict[str, list[tuple[float, float]] | None] = {}
    paths: dict[str, Path] = {}
    for name in (cfg.recordings if names is None else names):
        rec = session.recording(name)
        keep = kept_ranges(session, rec) if kept_only else None
        hit = None
        for k in ([None, keep] if keep is not None else [None]):
            path = _cache_path(session, rec, cfg, keep=k)
            if cfg.cache and hit is None and path.is_file():
                hit = _load_cached(path, len(cfg.frame_features))
        if hit is not None:
            out[name] = hit
            if hits is not None:
                hits.add(name)
        else:
            todo[name] = keep
            paths[name] = _cache_path(session, rec, cfg, keep=keep)
    if not todo:
        return out
    if not cfg.allow_partial:  # a damaged bag stops the build now, naming the chunk (tolerant reads count it)
        for name in todo:
            verify_bag(session.recording(name).bag, topics={_source_topic(session, cfg.noise), session.topics.cloud})
    progress = _counted(progress, cfg, todo)
    n_workers = workers or cfg.workers or _default_workers(cfg, todo)
    if scheduler is None:
        n_workers = cap_workers(n_workers)  # local processes: one per CPU at most
    if scheduler is None and n_workers <= 1:
        for name, keep in todo.items():
            out[name] = compute_frame_features(session, name, cfg, progress=progress, keep=keep)
            if cfg.cache:
                _store(paths[name], out[name])
        return out
    MstNormalizer.for_box(cfg.box)  # a new box's table: computed and cached once, not in every worker
    if cfg.noise.mode == "background" and cfg.cache:
        for name in todo:  # built (and cached) once, before the workers need it: in chunks, on them
            _background_model(session, session.recording(name), cfg, progress=progress,
                              workers=n_workers if scheduler is None else 1)
    tasks = _plan_chunks(cfg, todo, n_workers if scheduler is None else max(n_workers, 2))
    if scheduler is not None:
        chunks = _run_dask(cfg, tasks, scheduler, progress=progress)
    else:
        chunks = _run_processes(cfg, tasks, n_workers, progress=progress)
    for name in todo:
        out[name] = _assemble(session, name, cfg, [c for t, c in zip(tasks, chunks) if t.recording == name])
        if cfg.cache:
            _store(paths[name], out[name])
    return out


def _bar(total: int, progress: ProgressArg, desc: str) -> Any:
    if not progress or counter_of(progress) is not None:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="chunk", file=sys.stderr, dynamic_ncols=True)


def _run_processes(cfg: DatasetConfig, tasks: list[_Task], n_workers: int, *, progress: ProgressArg
                   ) -> list[dict[str, Any]]:
    """Results of ``tasks`` (in task order) from a pool of ``n_workers`` processes."""
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    from rainfall_core.workers import process_pool

    # Spawned workers that die with this process; an interrupt stops them at once (workers).
    bar = _bar(len(tasks), progress, "features")
    results: dict[int, dict[str, Any]] = {}
    try:
        with process_pool(min(n_workers, len(tasks))) as pool:
            futures = {pool.submit(featurize_chunk, cfg.session, t.recording, cfg, t.start_s, t.stop_s, t.keep): i
                       for i, t in enumerate(tasks)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                if bar is not None:
                    bar.update(1)
                if isinstance(progress, FrameCounter):  # a chunk's featurized frames, as the serial pass counts them
                    progress.tick(len(results[futures[fut]]["t_s"]), "features", force=True)
    except BrokenProcessPool:
        # Worker processes could not start (e.g. a __main__ that spawn cannot re-import, as in an
        # interactive session): the same computation, in this process.
        warnings.warn("rainfall: worker processes failed to start; computing serially", RuntimeWarning,
                      stacklevel=2)
        for i, t in enumerate(tasks):
            if i not in results:
                results[i] = featurize_chunk(cfg.session, t.recording, cfg, t.start_s, t.stop_s, t.keep)
    finally:
        if bar is not None:
            bar.close()
    return [results[i] for i in range(len(tasks))]


def _run_dask(cfg: DatasetConfig, tasks: list[_Task], scheduler: Any, *, progress: ProgressArg) -> list[dict[str, Any]]:
    """Run on a Dask cluster. ``scheduler``: an address (``tcp://host:port``) or a ``distributed.Client``.

    The workers must see the bags at the same paths (a shared file system).
    """
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    if own:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"cannot connect to the Dask scheduler {scheduler}: {exc}") from None
    else:
        client = scheduler
    bar = _bar(len(tasks), progress, "features (dask)")
    try:
        futures = {}
        for i, t in enumerate(tasks):
            key = hashlib.sha256(repr((_cache_key(cfg.session, cfg.session.recording(t.recording), cfg, t.keep),
                                       t.start_s, t.stop_s)).encode()).hexdigest()[:16]
            futures[client.submit(featurize_chunk, cfg.session, t.recording, cfg, t.start_s, t.stop_s, t.keep,
                                  pure=False, key=f"features-{t.recording}-{key}")] = i
        results = {}
        for fut in as_completed(list(futures)):
            results[futures[fut]] = fut.result()
            if bar is not None:
                bar.update(1)
        return [results[i] for i in range(len(tasks))]
    finally:
        if bar is not None:
            bar.close()
        if own:
            client.close()


def build_problem(cfg: DatasetConfig, *, progress: ProgressArg = True, scheduler: Any = None,
                  workers: int | None = None) -> RegressionProblem:
    """The regression problem of ``cfg``.

    Training windows come from the segments outside the validation ranges; validation windows
    only from inside them; no window spans both. Window rows are in manifest recording order,
    then time order.
    """
    session = cfg.session
    if session.truth_csv is not None:  # before any long work: the truth must cover the frames used
        from rainfall_core.io.truth import truth_at

        for name in cfg.recordings:
            ends = np.asarray(kept_ranges(session, session.recording(name)), dtype=np.float64).ravel()
            truth_at(session.truth_csv, ends, recording=name)
    arrays = _compute_all(cfg, progress=progress, scheduler=scheduler, workers=workers, kept_only=True)
    metadata = _loss_metadata(cfg, arrays)
    empty = empty_features_warning(cfg, {name: arrays[name]["n_points"] for name in cfg.recordings})
    if empty:
        metadata["warnings"] = [empty]
    parts: dict[int, dict[str, list]] = {s: {"X": [], "y": [], "t": [], "src": [], "grp": [], "truth": [],
                                             "noise": []} for s in (SPLIT_TRAIN, SPLIT_VAL)}
    has_truth = session.truth_csv is not None
    particles = None if has_truth else _particle_counts(session)
    for name in cfg.recordings:
        table = _table(session, session.recording(name), cfg, arrays[name])
        w = table_windows(table, cfg)
        split = w.group % 2
        if table.truth_mmh is not None:  # the same windows as y: the mean over each window's frames
            truth = mean_over_windows(table.truth_mmh, w.start, cfg.frames_per_window)
        if particles is not None:
            noise = _target_noise(session, session.recording(name), cfg, table, w, particles)
        for s in (SPLIT_TRAIN, SPLIT_VAL):
            m = split == s
            parts[s]["X"].append(w.X[m])
            parts[s]["y"].append(w.y[m])
            if table.truth_mmh is not None:
                parts[s]["truth"].append(truth[m])
            if particles is not None:
                parts[s]["noise"].append(noise[m])
            parts[s]["t"].append(w.t_s[m])
            parts[s]["src"].append(np.full(int(m.sum()), name))
            # Group id "<recording>:<k>": the k-th kept constant-rate segment (model selection
            # holds out whole segments: their windows overlap and share the rain).
            parts[s]["grp"].append(np.array([f"{name}:{k}" for k in w.group[m] // 2], dtype=str))
    names = cfg.feature_names

    def cat(s: int, k: str) -> np.ndarray:
        a = parts[s][k]
        if k == "X":
            return np.vstack(a) if a else np.zeros((0, len(names)))
        return np.concatenate(a) if a else np.zeros(0)

    if len(cat(SPLIT_TRAIN, "y")) == 0:
        raise DataError(f"{session.root}: no training window of {cfg.duration_s} s fits in the kept parts of "
                        f"the segments of {', '.join(cfg.recordings)} (segments too short for the duration, or "
                        "covered by validation ranges?)")
    return make_problem(cat(SPLIT_TRAIN, "X"), cat(SPLIT_TRAIN, "y"), cat(SPLIT_VAL, "X"), cat(SPLIT_VAL, "y"), names,
                        t_train=cat(SPLIT_TRAIN, "t"), t_val=cat(SPLIT_VAL, "t"),
                        source_train=cat(SPLIT_TRAIN, "src").astype(str),
                        source_val=cat(SPLIT_VAL, "src").astype(str), group_train=cat(SPLIT_TRAIN, "grp").astype(str),
                        group_val=cat(SPLIT_VAL, "grp").astype(str),
                        truth_train=cat(SPLIT_TRAIN, "truth") if has_truth else None,
                        truth_val=cat(SPLIT_VAL, "truth") if has_truth else None,
                        target_noise_train=cat(SPLIT_TRAIN, "noise") if particles is not None else None,
                        target_noise_val=cat(SPLIT_VAL, "noise") if particles is not None else None,
                        origin=str(session.root), metadata=metadata)


def _particle_counts(session: Session) -> np.ndarray | None:
    """The disdrometer log's particle counts (Parsivel field 11), when it is a telegram log that
    has them for every reading; else None."""
    from rainfall_core.preprocess.counting_noise import telegram_particle_counts

    d = session.disdrometer
    return telegram_particle_counts(d.csv) if d.csv is not None else None


def _target_noise(session: Session, rec: Recording, cfg: DatasetConfig, table: FrameTable, w: Windows,
                  particles: np.ndarray) -> np.ndarray:
    """(N,) standard deviation of each window's target (mm/h) from the disdrometer's counting noise,
    carried through the same chain as the targets (:mod:`rainfall_core.preprocess.counting_noise`)."""
    from rainfall_core.preprocess.counting_noise import reading_noise_sd, window_target_noise

    t, r, source = ground_truth_for(session, rec)
    if len(particles) != len(t):
        raise DataError(f"{source}: {len(particles)} particle counts for {len(t)} readings")
    segments = session.segments_of(rec.name)

    def targets(readings: np.ndarray) -> np.ndarray:
        rate, _ = filter_ground_truth(t, readings, segments, where=source).at(table.t_s)
        return mean_over_windows(rate, w.start, cfg.frames_per_window)

    seed = int(hashlib.sha256(rec.name.encode()).hexdigest()[:8], 16)
    return window_target_noise(t, r, reading_noise_sd(r, particles), targets, seed=seed)


#: Frames read (evenly over the first recording) to find the stage that removed every point.
EMPTY_PROBE_FRAMES = 12
#: The head of the all-zero-features warning (the page labels the warning by it).
ALL_ZERO_FEATURES = "all-zero features"


def empty_features_warning(cfg: DatasetConfig, n_points: dict[str, np.ndarray]) -> str | None:
    """A one-line warning when no featurized frame kept a noise point (every window feature is
    then 0 and no model can tell the rain rates apart), naming the stage that removed them all:
    the crop box, the noise extraction, the exclusion boxes or the intensity range; else None.

    Args:
        n_points: recording -> (F,) noise points of each featurized frame (``FrameTable.n_points``).
    """
    frames = sum(len(v) for v in n_points.values())
    if frames == 0 or any(int(np.sum(v)) > 0 for v in n_points.values()):
        return None
    stage, key = _stage_removing_every_point(cfg, next(iter(n_points)))
    return (f"{ALL_ZERO_FEATURES}: {stage} removes every point of the {frames} frames of "
            f"{', '.join(n_points)} (every window feature is 0: a model cannot tell the rain rates apart); "
            f"change {key}")


def _stage_removing_every_point(cfg: DatasetConfig, recording: str) -> tuple[str, str]:
    """(the stage, its settings keys) that leaves no point in a few frames of ``recording``: each
    stage of :func:`featurize_chunk` in turn on the same frames, read uncropped."""
    from rainfall_core.io.bags import read_cloud_at

    session = cfg.session
    rec = session.recording(recording)
    topic = _source_topic(session, cfg.noise)
    times = frame_times_ns(session, rec, cfg)
    picks = np.unique(np.linspace(0, len(times) - 1, min(EMPTY_PROBE_FRAMES, len(times))).astype(int))
    frames = [read_cloud_at(rec.bag, topic, int(times[i]), label_field=cfg.noise.label_field) for i in picks]
    box = cfg.box
    if not any(len(f.points) for f in frames):
        return f"the recording's topic {topic} (its clouds hold no points)", "the recordings or topics"
    cropped = [replace(f, points=f.points[box.mask(f.points)]) for f in frames]
    if not any(len(f.points) for f in cropped):
        return (f"the crop box ({box.size_m:g} m, z {box.z_min_m:g}..{box.z_max_m:g} m)",
                "crop_size_m, z_min_m or z_max_m")
    extract = _mode_extractor(session, rec, cfg, progress=False)
    noise = [extract(f) for f in cropped]
    if not any(len(p) for p in noise):
        return f"the noise extraction (noise = {cfg.noise.mode})", "noise"
    boxes = PointGate(exclusions=cfg.gate.exclusions)
    unboxed = [boxes.apply(p) for p in noise]
    if not any(len(p) for p in unboxed):
        return f"the exclusion boxes ({len(cfg.gate.exclusions)}, exclude_boxes)", "exclude_boxes"
    if cfg.gate.intensity_range is not None:
        lo, hi = cfg.gate.intensity_range
        return (f"the intensity range {lo:g}..{hi:g} (intensity_min, intensity_max)",
                "intensity_min or intensity_max")
    return "the crop box and the point gate", "the crop box or the point gate"


def _loss_metadata(cfg: DatasetConfig, arrays: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """``{"partial": {...}}`` when a tolerant build (``allow_partial``) skipped messages, else ``{}``.

    Per recording: messages the index lists that could not be read (``lost_messages``), the
    messages read, the lost fraction and where (``notes``, one line per damaged place);
    ``background_lost_messages``: those the ``background`` mode's occupancy pass could not read
    (its static voxels come from the other frames; its notes start "background occupancy pass").
    """
    recs = {}
    for name in cfg.recordings:
        a = arrays[name]
        if "lost" not in a:
            continue
        lost, read = int(a["lost"]), int(a["messages"])
        recs[name] = {"bag": str(cfg.session.recording(name).bag), "topic": _source_topic(cfg.session, cfg.noise),
                      "lost_messages": lost, "read_messages": read,
                      "lost_fraction": lost / max(lost + read, 1),
                      "notes": [str(n) for n in a["loss_notes"]]}
        if cfg.noise.mode == "background":
            recs[name]["background_lost_messages"] = int(a.get("background_lost", 0))
    if not recs:
        return {}
    partial: dict[str, Any] = {"lost_messages": sum(r["lost_messages"] for r in recs.values()), "recordings": recs}
    if cfg.noise.mode == "background":
        partial["background_lost_messages"] = sum(r["background_lost_messages"] for r in recs.values())
    return {"partial": partial}
