"""A recording's timeline: its windows, their targets, a model's posterior for each, the disdrometer.

What the inspector shows along a recording, computed with the code of the problem files: the
windows are :func:`rainfall_core.pipeline.table_windows` of the whole-recording frame table (so
inside the kept ground-truth pieces they are exactly the rows :func:`~rainfall_core.pipeline.build_problem`
writes, and outside them they carry a NaN target); the disdrometer trace is the raw log and the
filtered, trimmed ground truth of :func:`rainfall_core.preprocess.filter_ground_truth`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rainfall_core.io.session import Recording, Session
from rainfall_core.model.posterior import RECORD_KEYS, RECORD_MATRICES
from rainfall_core.settings import DatasetSettings

__all__ = ["DisdrometerTrace", "RecordingTimeline", "disdrometer_trace", "mixture_quantiles", "posterior_summary",
           "recording_timeline", "window_kinds", "BAND_QUANTILES", "TRACE_MARGIN_S", "WINDOW_KINDS"]

#: The posterior band of the timeline: the 5 %..95 % quantile range of the mixture.
BAND_QUANTILES = (0.05, 0.95)
#: What a window of the timeline covers: ``kept`` (inside one kept ground-truth piece: a row of the
#: problem file), ``trimmed`` (inside one constant-rate segment, but in the part the ground truth
#: trims), ``transition`` (it spans a set-point change, or lies outside every segment).
WINDOW_KINDS = ("kept", "trimmed", "transition")
#: Disdrometer readings kept before the first and after the last frame, s.
TRACE_MARGIN_S = 60.0

#: Posterior arrays of a timeline: the posterior's record (``model.posterior.RECORD_KEYS``) and
#: the band; (N,) each, except gate_probs (N, K) and expert_* (N, M).
POSTERIOR_KEYS = (*RECORD_KEYS, "band_lo_mmh", "band_hi_mmh")


@dataclass(frozen=True, eq=False)
class DisdrometerTrace:
    """The disdrometer during a recording: (T,) times (unix s), raw rate and the filtered ground
    truth (mm/h; NaN where trimmed or outside every segment)."""

    t_s: np.ndarray
    raw_mmh: np.ndarray
    filtered_mmh: np.ndarray

    def around(self, t0_s: float, t1_s: float, margin_s: float = TRACE_MARGIN_S) -> DisdrometerTrace:
        """The readings within ``[t0_s - margin_s, t1_s + margin_s]``."""
        keep = (self.t_s >= t0_s - margin_s) & (self.t_s <= t1_s + margin_s)
        return DisdrometerTrace(self.t_s[keep], self.raw_mmh[keep], self.filtered_mmh[keep])


@dataclass(frozen=True, eq=False)
class RecordingTimeline:
    """Windows of one recording and a model's posterior for each (F frames, N windows).

    Attributes:
        recording: its name.
        frame_t_s: (F,) frame times, s.
        window_t_s: (N,) window centre times; window_end_s (N,) the time its last frame is logged.
        group: (N,) ``kept piece * 2 + split`` (negative outside the kept pieces).
        X: (N, D) window features; target_mmh (N,) the window target (NaN outside the kept pieces).
        kind: (N,) one of :data:`WINDOW_KINDS` per window (:func:`window_kinds`).
        posterior: the arrays of :data:`POSTERIOR_KEYS` (NaN / empty without a model, or when the
            model does not fit these features).
        trace: the disdrometer around the recording.
        mismatch: how the model's dataset differs from these features
            (:func:`rainfall_core.model_match.differences`); non-empty means no posterior.
        settings: the dataset settings its windows were made with (the config's).
        model_id: the caller's name of the model whose posterior it carries (None: no model).
    """

    recording: str
    frame_t_s: np.ndarray
    window_t_s: np.ndarray
    window_end_s: np.ndarray
    group: np.ndarray
    X: np.ndarray
    target_mmh: np.ndarray
    kind: np.ndarray
    posterior: dict[str, np.ndarray]
    trace: DisdrometerTrace
    mismatch: tuple[Any, ...] = ()
    settings: DatasetSettings = DatasetSettings()
    model_id: str | None = None

    def window_at(self, t_s: float) -> int | None:
        """Index of the newest window complete at time ``t_s`` (None before the first one)."""
        i = int(np.searchsorted(self.window_end_s, t_s, side="right")) - 1
        return i if i >= 0 else None


def disdrometer_trace(session: Session, rec: Recording) -> DisdrometerTrace:
    """The whole disdrometer log for ``rec`` with its filtered, trimmed ground truth."""
    from rainfall_core.pipeline import ground_truth_for
    from rainfall_core.preprocess import filter_ground_truth

    t, rate, source = ground_truth_for(session, rec)
    t = np.asarray(t, dtype=float)
    rate = np.asarray(rate, dtype=float)
    gt = filter_ground_truth(t, rate, session.segments_of(rec.name), where=source)
    filtered, valid = gt.at(t)
    return DisdrometerTrace(t, rate, np.where(valid, filtered, np.nan))


def mixture_quantiles(posterior: Any, qs: Sequence[float], *,
                      support_mmh: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Quantiles of each sample's mixture: bisection on its exact CDF
    (:func:`rainfall_core.model.pdf_grid.mixture_quantiles`; a grid over the support misses narrow
    experts).

    Returns one (N,) array per entry of ``qs`` (mm/h).
    """
    from rainfall_core.model.pdf_grid import mixture_quantiles as quantiles

    return quantiles(posterior.expert_weights, posterior.expert_means, posterior.expert_stds, support_mmh, qs)


def posterior_summary(model: Any, X: np.ndarray) -> dict[str, np.ndarray]:
    """The :data:`POSTERIOR_KEYS` arrays of ``model`` (a fitted mixture of experts) on windows ``X``
    (N, D); NaN (and (N, 0) gate / expert arrays) when ``model`` is None or N = 0."""
    n = len(X)
    if model is None or n == 0:
        nan = np.full(n, np.nan)
        empty = np.zeros((n, 0))
        return {k: (empty if k in RECORD_MATRICES else nan) for k in POSTERIOR_KEYS}
    post = model.posterior(X)
    lo, hi = mixture_quantiles(post, BAND_QUANTILES, support_mmh=post.support)
    return {**post.record(), "band_lo_mmh": np.asarray(lo, dtype=float), "band_hi_mmh": np.asarray(hi, dtype=float)}


def window_kinds(start_s: np.ndarray, end_s: np.ndarray, group: np.ndarray, segments: Sequence[Any]) -> np.ndarray:
    """(N,) :data:`WINDOW_KINDS` of windows from their first to their last frame time (s).

    ``group``: the windows' groups (>= 0 inside a kept ground-truth piece); ``segments``: the
    recording's constant-rate segments (``start_s``, ``end_s``)."""
    start = np.asarray(start_s, dtype=float)
    end = np.asarray(end_s, dtype=float)
    inside_one = np.zeros(len(start), bool)
    for seg in segments:
        inside_one |= (start >= seg.start_s) & (end <= seg.end_s)
    kind = np.where(inside_one, "trimmed", "transition").astype(object)
    kind[np.asarray(group) >= 0] = "kept"
    return kind.astype(str)


def recording_timeline(cfg: Any, table: Any, model: Any = None, trace: DisdrometerTrace | None = None, *,
                       model_record: dict[str, Any] | None = None, model_id: str | None = None) -> RecordingTimeline:
    """The timeline of the recording of ``table`` (a whole-recording
    :class:`~rainfall_core.pipeline.FrameTable` of ``cfg``, a
    :class:`~rainfall_core.dataset.DatasetConfig`), with ``model``'s posterior if given.

    ``trace``: the disdrometer trace (default: read now with :func:`disdrometer_trace`).
    ``model_record``: the dataset record of ``model`` (:mod:`rainfall_core.model_match`); when it
    differs from the features of ``cfg`` the timeline carries the differences and no posterior:
    the model would be applied to features it was not trained on. ``model_id``: the caller's name
    of ``model`` (kept on the timeline).
    """
    from rainfall_core.model_match import dataset_record, differences
    from rainfall_core.pipeline import table_windows

    w = table_windows(table, cfg, kept_only=False)
    frame_t = np.asarray(table.t_s, float)
    J = cfg.frames_per_window
    window_end = frame_t[w.start + J - 1] if len(w.start) else np.zeros(0)
    window_start = frame_t[w.start] if len(w.start) else np.zeros(0)
    X = np.asarray(w.X, dtype=float)
    if trace is None:
        trace = disdrometer_trace(cfg.session, cfg.session.recording(table.recording))
    if len(frame_t):
        trace = trace.around(float(frame_t[0]), float(frame_t[-1]))
    mismatch: tuple[Any, ...] = ()
    if model is not None and model_record is not None:
        mismatch = differences(model_record, dataset_record(cfg))
    kind = window_kinds(window_start, window_end, w.group, cfg.session.segments_of(table.recording))
    return RecordingTimeline(recording=table.recording, frame_t_s=frame_t, window_t_s=np.asarray(w.t_s, float),
                             window_end_s=np.asarray(window_end, float), group=np.asarray(w.group), X=X,
                             target_mmh=np.asarray(w.y, float), kind=kind,
                             posterior=posterior_summary(None if mismatch else model, X), trace=trace,
                             mismatch=mismatch, settings=cfg.settings, model_id=None if model is None else model_id)
