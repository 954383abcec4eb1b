"""Per-frame features of one recording: each frame decoded, cropped, its noise extracted, featurized once.

:func:`featurize_chunk` computes the features (``cfg.frame_features``, e.g. count, intensity,
range, normalized MST: :func:`rainfall_core.features.frame.frame_features`) of the frames of
one time chunk of a recording; :func:`assemble` joins the chunks of a recording into exactly
what one pass (:func:`compute_frame_features`) gives. Both are plain functions of picklable
arguments: the tasks of local processes or of a Dask cluster.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import BagError
from rainfall_core.features.frame import frame_features
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.io.bags import ReadLoss, iter_clouds, topic_message_count
from rainfall_core.io.session import Session
from rainfall_core.pipeline.noise_extraction import noise_extractor
from rainfall_core.pipeline.sources import source_topic
from rainfall_core.progress import FrameCounter, ProgressArg, iter_progress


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
    topic = source_topic(session, cfg.noise)
    background_loss = ReadLoss()
    extract = noise_extractor(session, rec, cfg, progress=progress, background_loss=background_loss)
    normalizer = MstNormalizer.for_box(cfg.box)
    select = None if keep is None else _selector(keep)
    loss = ReadLoss() if cfg.allow_partial else None
    ts, rows, counts = [], [], []
    messages, nonempty = 0, False
    total = topic_message_count(rec.bag, topic) if progress and start_s is None and stop_s is None else None
    frames = iter_clouds(rec.bag, topic, start_s, stop_s, bounds=cfg.box.bounds, label_field=cfg.noise.label_field,
                         select=select, loss=loss)
    # A build's counter (``chunks.build_counter``) counts the frames featurized: those outside
    # ``keep`` come undecoded at almost no cost, and counting them would make the time left far too short.
    counter = progress if isinstance(progress, FrameCounter) else None
    stage = f"{rec.name}: features"
    for f in (frames if counter is not None else iter_progress(frames, progress, stage, total)):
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


def assemble(session: Session, recording: str, cfg: DatasetConfig, chunks: Sequence[dict[str, Any]]
             ) -> dict[str, np.ndarray]:
    """One recording's frame features from its chunks (in bag-time order): exactly what one pass gives."""
    rec = session.recording(recording)
    topic = source_topic(session, cfg.noise)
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
    if lost or background_lost:  # only under cfg.allow_partial; kept out of the cache (table_cache.store_table)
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
    :func:`~rainfall_core.pipeline.ground_truth.kept_ranges`. A plain function of picklable arguments.
    """
    chunk = featurize_chunk(session, recording, cfg, keep=keep, progress=progress)
    return assemble(session, recording, cfg, [chunk])
