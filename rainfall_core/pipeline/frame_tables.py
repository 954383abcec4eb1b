"""A recording's frame table: its per-frame features with the ground truth aligned to the frames.

The filtered disdrometer readings are evaluated at each frame time (a frame outside every kept
piece of a segment has no target), each frame is marked training or validation by the session's
validation ranges, and a simulated session's true rain rate is read at the frame times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import DataError
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.feature_build import featurize_recordings
from rainfall_core.pipeline.ground_truth import ground_truth_for
from rainfall_core.preprocess.ground_truth import filter_ground_truth
from rainfall_core.progress import ProgressArg

#: ``FrameTable.split`` of a training frame and of a validation frame.
SPLIT_TRAIN, SPLIT_VAL = 0, 1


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


def table_of(session: Session, rec: Recording, cfg: DatasetConfig, arrays: dict[str, np.ndarray]) -> FrameTable:
    """The frame table of ``rec``'s per-frame features ``arrays`` (``{"t_s" (F,), "values" (F, K),
    "n_points" (F,)}``): the ground truth at the frame times, the split, the truth. DataError
    naming the disdrometer source when no frame lies in a kept piece of the ground truth."""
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
    arrays = featurize_recordings(cfg, progress=progress, scheduler=None, workers=workers, names=(rec.name,))
    return table_of(session, rec, cfg, arrays[rec.name])
