"""From a cropped frame to its rain-noise points: the noise mode, then the point gate.

The frames come cropped while decoding (the crop box's bounds). :func:`noise_extractor` sets up
one recording's extraction once (``none``, ``label``, ``background``: an occupancy model of the
static scene over the whole recording, ``map``: a static map cloud and the platform's poses) and
returns a function frame -> noise points (structured (P,) array, fields ``x y z intensity ...``,
m), with the exclusion boxes and the intensity range (:class:`~rainfall_core.preprocess.exclusion.PointGate`)
applied after the mode.

The ``background`` occupancy pass is cached on disk like the frame tables
(:mod:`rainfall_core.pipeline.table_cache`) and may run in time chunks on several processes
(:func:`occupancy_chunk`; occupancy counts add up).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rainfall_core.cachefile import discard, load_arrays, store_arrays
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import BagError, ConfigError
from rainfall_core.io.bags import Frame, ReadLoss, iter_clouds, read_poses, topic_message_count
from rainfall_core.io.poses import PoseTrack
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.chunks import occupancy_edges
from rainfall_core.pipeline.table_cache import cache_path
from rainfall_core.preprocess.noise import BackgroundModel, MapFilter, extract_label, load_map_cloud
from rainfall_core.progress import FrameCounter, ProgressArg, chunk_bar, iter_progress


def noise_extractor(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
                    background_loss: ReadLoss | None = None) -> Callable[[Frame], np.ndarray]:
    """A function frame -> its rain-noise points (the frame is already cropped), then the point
    gate (exclusion boxes, intensity range) applied."""
    extract = mode_extractor(session, rec, cfg, progress=progress, background_loss=background_loss)
    if not cfg.gate.active:
        return extract
    gate = cfg.gate
    return lambda f: gate.apply(extract(f))


def mode_extractor(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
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
        model = background_model(session, rec, cfg, progress=progress)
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


def background_model(session: Session, rec: Recording, cfg: DatasetConfig, *, progress: ProgressArg,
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
    path = cache_path(session, rec, cfg, kind="background")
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
    for f in iter_progress(iter_clouds(rec.bag, session.topics.cloud, start_s, stop_s, bounds=box.bounds,
                                       label_field=noise.label_field, loss=loss),
                           progress, f"{rec.name}: background", total):
        part.add(f.points)
    return {"counts": part.counts, "frames": part.frames, "lost": loss.lost if loss else 0,
            "notes": list(loss.notes) if loss else []}


def _occupancy_in_chunks(session: Session, rec: Recording, cfg: DatasetConfig, workers: int, *,
                         progress: ProgressArg) -> list[dict[str, Any]]:
    """The occupancy pass over ``rec`` as :func:`occupancy_chunk` tasks on ``workers`` processes
    (:func:`~rainfall_core.pipeline.chunks.occupancy_edges`), in bag order."""
    from rainfall_core.workers import process_pool

    edges = occupancy_edges(session, rec, workers)
    bar = chunk_bar(len(edges) - 1, progress, f"{rec.name}: background")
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
