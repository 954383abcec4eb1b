"""The work plan of a feature build: time chunks of the recordings, worker counts, progress totals.

The work is cut into time chunks of the recordings (:func:`chunk_bounds`, :func:`plan_chunks`),
run by local processes or on a Dask cluster; the results equal a serial run because the chunks
cover every message exactly once (bag time ``[start, stop)``, the first and last open-ended) and
are joined in bag order. The same cuts serve the ``background`` mode's occupancy pass.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from rainfall_core.dataset import DatasetConfig
from rainfall_core.io.bags import bag_time_span_s, topic_message_count
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.sources import source_topic
from rainfall_core.pipeline.table_cache import cache_path
from rainfall_core.progress import ProgressArg, counter_of

#: Time chunks per worker process when recordings are split across workers: several, because
#: the cost per frame follows the rain rate along a recording, and workers that finish their
#: cheap chunks early take the next ones.
CHUNKS_PER_WORKER = 8
#: No smaller chunks than this many frames (each chunk opens the bag: ~30 ms).
MIN_FRAMES_PER_CHUNK = 250
#: Without an explicit worker count, one more worker process per this many frames to featurize
#: (about 1.5 s of work at ~1 ms per frame), up to the CPU count.
MIN_FRAMES_PER_WORKER = 1500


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


def occupancy_edges(session: Session, rec: Recording, workers: int) -> list[float | None]:
    """Bag-time edges (s; None: open-ended) of the chunks of the ``background`` occupancy pass
    over ``rec`` on ``workers`` processes: up to :data:`CHUNKS_PER_WORKER` per worker, none
    smaller than :data:`MIN_FRAMES_PER_CHUNK` frames."""
    n = max(1, min(CHUNKS_PER_WORKER * workers, int(topic_message_count(rec.bag, session.topics.cloud)
                                                     // MIN_FRAMES_PER_CHUNK)))
    return [None, *chunk_bounds([bag_time_span_s(rec.bag)], n), None]


@dataclass(frozen=True)
class ChunkTask:
    """One time chunk of one recording: the arguments of
    :func:`~rainfall_core.pipeline.featurize.featurize_chunk`."""

    recording: str
    start_s: float | None
    stop_s: float | None
    keep: tuple[tuple[float, float], ...] | None


def plan_chunks(cfg: DatasetConfig, todo: dict[str, list[tuple[float, float]] | None], n_workers: int
                ) -> list[ChunkTask]:
    """Split the recordings into time chunks, each recording in proportion to its frames to
    featurize: up to ``CHUNKS_PER_WORKER`` per worker (a recording's rain, and so the cost per
    frame, changes along it; many chunks handed out as workers free up even that out), none
    smaller than ``MIN_FRAMES_PER_CHUNK`` (opening the bag costs ~30 ms per chunk).

    Args:
        todo: recording name -> the kept ranges to featurize (None: every frame).
    """
    session = cfg.session
    spans, frames = {}, {}
    for name, keep in todo.items():
        rec = session.recording(name)
        # A background model built inside every worker would cost a whole pass each: only split
        # when it can be built once here and shared through the cache.
        if n_workers > 1 and (cfg.noise.mode != "background" or cfg.cache):
            spans[name] = list(keep) if keep is not None else [bag_time_span_s(rec.bag)]
            frames[name] = frames_to_featurize(cfg, name, keep)
    total = sum(frames.values())
    n_total = min(CHUNKS_PER_WORKER * n_workers, max(n_workers, int(total // MIN_FRAMES_PER_CHUNK)))
    tasks: list[ChunkTask] = []
    for name, keep in todo.items():
        n = max(1, round(n_total * frames[name] / total)) if frames.get(name) else 1
        cuts = chunk_bounds(spans[name], n) if n > 1 else []
        edges = [None, *cuts, None]
        k = tuple(keep) if keep is not None else None
        tasks.extend(ChunkTask(name, edges[i], edges[i + 1], k) for i in range(len(edges) - 1))
    return tasks


def frames_to_featurize(cfg: DatasetConfig, name: str, keep: Sequence[tuple[float, float]] | None) -> float:
    """About how many frames of recording ``name`` need features (all, or those in ``keep``)."""
    rec = cfg.session.recording(name)
    count = float(topic_message_count(rec.bag, source_topic(cfg.session, cfg.noise)))
    if keep is not None:
        a, b = bag_time_span_s(rec.bag)
        count *= min(1.0, sum(e - s for s, e in keep) / (b - a)) if b > a else 1.0
    return count


def default_workers(cfg: DatasetConfig, todo: dict[str, list[tuple[float, float]] | None]) -> int:
    """One process per CPU, but only as many as the frames to featurize keep busy: a spawned
    worker costs about half a second to start (imports, compiled kernels), which a short
    recording does not pay back."""
    frames = sum(frames_to_featurize(cfg, name, keep) for name, keep in todo.items())
    return int(max(1, min(os.cpu_count() or 1, frames // MIN_FRAMES_PER_WORKER)))


def build_counter(progress: ProgressArg, cfg: DatasetConfig,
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
        counter.add_total(int(round(frames_to_featurize(cfg, name, keep))))
        if cfg.noise.mode == "background" and not (
                cfg.cache and cache_path(session, rec, cfg, kind="background").is_file()):
            counter.add_total(topic_message_count(rec.bag, source_topic(session, cfg.noise)))
    return counter
