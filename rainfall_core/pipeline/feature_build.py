"""Per-frame features of a dataset's recordings: from the disk cache, else computed in parallel.

:func:`featurize_recordings` serves each recording from the cache
(:mod:`rainfall_core.pipeline.table_cache`) when it can, and computes the rest in one process,
in time chunks on local worker processes, or on a Dask distributed cluster given a scheduler
address (:mod:`rainfall_core.pipeline.chunks`); the assembled tables equal one serial pass.
A problem file needs only the frames inside the ground truth's kept ranges: those are the only
ones decoded and featurized then (a cached table of every frame still serves).
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.io.bags import verify_bag
from rainfall_core.pipeline.chunks import ChunkTask, build_counter, default_workers, plan_chunks
from rainfall_core.pipeline.featurize import assemble, compute_frame_features, featurize_chunk
from rainfall_core.pipeline.ground_truth import kept_ranges
from rainfall_core.pipeline.noise_extraction import background_model
from rainfall_core.pipeline.sources import source_topic
from rainfall_core.pipeline.table_cache import cache_key, cache_path, load_table, store_table
from rainfall_core.progress import FrameCounter, ProgressArg, chunk_bar
from rainfall_core.workers import cap_workers


def featurize_recordings(cfg: DatasetConfig, *, progress: ProgressArg, scheduler: Any, workers: int | None,
                         kept_only: bool = False, names: Sequence[str] | None = None, hits: set[str] | None = None
                         ) -> dict[str, dict[str, np.ndarray]]:
    """Frame features of every selected recording (or of ``names``): cache hits first, the rest in parallel.

    ``kept_only``: only the frames in the ground truth's kept ranges are needed (a problem file):
    a cached table of all frames still serves, otherwise only the kept frames are computed and
    cached as a table of their own. The work is split into time chunks, so that even a single
    recording keeps every worker busy; the assembled tables equal one serial pass. ``hits``
    receives the names of the recordings served by the disk cache.

    Returns:
        recording -> ``{"t_s" (F,), "values" (F, K), "n_points" (F,)}`` (plus the loss entries of
        :func:`~rainfall_core.pipeline.featurize.assemble` when a tolerant build skipped messages).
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
            path = cache_path(session, rec, cfg, keep=k)
            if cfg.cache and hit is None and path.is_file():
                hit = load_table(path, len(cfg.frame_features))
        if hit is not None:
            out[name] = hit
            if hits is not None:
                hits.add(name)
        else:
            todo[name] = keep
            paths[name] = cache_path(session, rec, cfg, keep=keep)
    if not todo:
        return out
    if not cfg.allow_partial:  # a damaged bag stops the build now, naming the chunk (tolerant reads count it)
        for name in todo:
            verify_bag(session.recording(name).bag, topics={source_topic(session, cfg.noise), session.topics.cloud})
    progress = build_counter(progress, cfg, todo)
    n_workers = workers or cfg.workers or default_workers(cfg, todo)
    if scheduler is None:
        n_workers = cap_workers(n_workers)  # local processes: one per CPU at most
    if scheduler is None and n_workers <= 1:
        for name, keep in todo.items():
            out[name] = compute_frame_features(session, name, cfg, progress=progress, keep=keep)
            if cfg.cache:
                store_table(paths[name], out[name])
        return out
    MstNormalizer.for_box(cfg.box)  # a new box's table: computed and cached once, not in every worker
    if cfg.noise.mode == "background" and cfg.cache:
        for name in todo:  # built (and cached) once, before the workers need it: in chunks, on them
            background_model(session, session.recording(name), cfg, progress=progress,
                             workers=n_workers if scheduler is None else 1)
    tasks = plan_chunks(cfg, todo, n_workers if scheduler is None else max(n_workers, 2))
    if scheduler is not None:
        chunks = _run_dask(cfg, tasks, scheduler, progress=progress)
    else:
        chunks = _run_processes(cfg, tasks, n_workers, progress=progress)
    for name in todo:
        out[name] = assemble(session, name, cfg, [c for t, c in zip(tasks, chunks) if t.recording == name])
        if cfg.cache:
            store_table(paths[name], out[name])
    return out


def problem_frame_features(cfg: DatasetConfig, recording: str, *, progress: ProgressArg = False
                           ) -> tuple[dict[str, np.ndarray], bool]:
    """Per-frame features of the frames of one recording a problem file uses (those in the kept
    ranges: :func:`~rainfall_core.pipeline.problem_file.build_problem` featurizes no other),
    through the disk cache, in this process.

    Returns:
        ``({"t_s", "values", "n_points"}, cache_hit)``: ``cache_hit`` is True when the table
        came from the disk cache (nothing was featurized), so callers never guess it from speed.
    """
    hits: set[str] = set()
    arrays = featurize_recordings(cfg, progress=progress, scheduler=None, workers=1, kept_only=True,
                                  names=(recording,), hits=hits)
    return arrays[recording], recording in hits


def _run_processes(cfg: DatasetConfig, tasks: list[ChunkTask], n_workers: int, *, progress: ProgressArg
                   ) -> list[dict[str, Any]]:
    """Results of ``tasks`` (in task order) from a pool of ``n_workers`` processes."""
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    from rainfall_core.workers import process_pool

    # Spawned workers that die with this process; an interrupt stops them at once (workers).
    bar = chunk_bar(len(tasks), progress, "features")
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


def _run_dask(cfg: DatasetConfig, tasks: list[ChunkTask], scheduler: Any, *, progress: ProgressArg
              ) -> list[dict[str, Any]]:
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
    bar = chunk_bar(len(tasks), progress, "features (dask)")
    try:
        futures = {}
        for i, t in enumerate(tasks):
            key = hashlib.sha256(repr((cache_key(cfg.session, cfg.session.recording(t.recording), cfg, t.keep),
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
