"""The windows of a frame table: mean and std of each per-frame feature over J consecutive frames.

J = ``cfg.frames_per_window`` (the sampling duration in frames), one window every
``cfg.step_frames`` frames; a window never spans two groups (kept pieces of a segment, training
or validation) nor a frame lost in the bag. The one rule of every problem file and of the
inspector's timeline (:func:`rainfall_core.features.windows.compute_windows` does the sums).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.features.windows import Windows, compute_windows
from rainfall_core.pipeline.frame_tables import FrameTable


def table_windows(table: FrameTable, cfg: DatasetConfig, *, kept_only: bool = True) -> Windows:
    """The windows of one recording's frame table: the rule of every problem file and of the inspector.

    A window lies inside one group, ``segment * 2 + split`` (one kept constant-rate piece of a
    segment, training or validation: no window spans both), and never across a gap in time of
    more than 1.5 frame intervals (a frame lost in the bag).

    Args:
        table: the recording's frame table (all frames, or only the kept ones).
        kept_only: only the windows of kept frames (those with ground truth), as in
            :func:`~rainfall_core.pipeline.problem_file.build_problem`. With False, also the
            windows outside the kept pieces (each lies wholly outside them, the groups break at
            their edges), whose target is NaN: the inspector's timeline. The windows inside the
            kept pieces are the same either way.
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
