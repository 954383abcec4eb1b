"""Windowed statistics: mean and standard deviation of each per-frame feature over J frames.

A window is J consecutive usable frames (J = sampling duration x frame rate; the paper uses 5, 10
and 15 s at 10 Hz); consecutive windows start ``step_frames`` apart (1 s by default). A window
never spans an unusable frame (no ground truth), a change of group (segment or split) or a gap in
time larger than ``max_gap_s``; windows start at the first frame of each such run.

Each frame's features are computed once, in the frame table; a window is a strided view of that
table, and its mean and standard deviation are reduced from the view in chunks (two-pass, so as
exact as ``numpy.mean``/``numpy.std`` on the window's rows, unlike running sums, which lose
digits when the spread is small against the mean). Standard deviations are population ones
(ddof = 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import DataError


def window_feature_names(names: Sequence[str]) -> tuple[str, ...]:
    """``mean_<f>, std_<f>`` for each per-frame feature, in order (the paper's feature vector)."""
    out: list[str] = []
    for n in names:
        out += [f"mean_{n}", f"std_{n}"]
    return tuple(out)


@dataclass(frozen=True, eq=False)
class Windows:
    """Window features of one recording.

    Attributes:
        X: (N, 2K) ``[mean_f1, std_f1, mean_f2, ...]``.
        y: (N,) mean target over the window's frames (mm/h).
        t_s: (N,) window centre (mean of its first and last frame times).
        start: (N,) index of each window's first frame.
        group: (N,) group label of each window's frames.
    """

    X: np.ndarray
    y: np.ndarray
    t_s: np.ndarray
    start: np.ndarray
    group: np.ndarray


def _runs(usable: np.ndarray, group: np.ndarray, t: np.ndarray, max_gap_s: float | None) -> list[tuple[int, int]]:
    """[start, end) of maximal runs of usable frames with one group and no time gap."""
    n = len(usable)
    brk = np.ones(n + 1, bool)
    if n > 1:
        brk[1:n] = (group[1:] != group[:-1]) | (usable[1:] != usable[:-1])
        if max_gap_s is not None:
            brk[1:n] |= np.diff(t) > max_gap_s
    edges = np.flatnonzero(brk)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if usable[a]]


def compute_windows(values: np.ndarray, t_s: np.ndarray, target: np.ndarray, *, frames_per_window: int,
                    step_frames: int, valid: np.ndarray | None = None, group: np.ndarray | None = None,
                    max_gap_s: float | None = None) -> Windows:
    """All windows of a frame table (see the module docstring).

    Args:
        values: (F, K) per-frame features.
        t_s: (F,) frame times, increasing.
        target: (F,) per-frame target (interpolated rain rate, mm/h); NaN marks an unusable frame.
        frames_per_window: J >= 1.
        step_frames: >= 1.
        valid: (F,) bool, frames that may be used (default: finite target).
        group: (F,) int labels; a window lies within one label (e.g. segment x split).
        max_gap_s: break runs where consecutive frames are further apart (default: 1.5 x the
            median frame interval).
    """
    values = np.asarray(values, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    F = len(t)
    if values.ndim != 2 or values.shape[0] != F or y.shape != (F,):
        raise DataError(f"window_features: values {values.shape}, times {t.shape} and target {y.shape} disagree")
    J, S = int(frames_per_window), int(step_frames)
    if J < 1 or S < 1:
        raise DataError(f"window_features: frames_per_window ({J}) and step_frames ({S}) must be >= 1")
    usable = np.isfinite(y) & np.all(np.isfinite(values), axis=1)
    if valid is not None:
        usable &= np.asarray(valid, bool)
    grp = np.zeros(F, np.int64) if group is None else np.asarray(group, np.int64)
    if max_gap_s is None and F > 1:
        max_gap_s = 1.5 * float(np.median(np.diff(t)))
    K = values.shape[1]
    Xs, ys, ts, starts, groups = [], [], [], [], []
    for a, b in _runs(usable, grp, t, max_gap_s):
        if b - a < J:
            continue
        s = a + np.arange(0, b - a - J + 1, S)
        # Windows are strided views of the frame table (no recomputation of frame features);
        # chunks bound the temporary (windows x J x K) copy to ~16 MB.
        view_v = np.lib.stride_tricks.sliding_window_view(values[a:b], J, axis=0)  # (n, K, J)
        view_y = np.lib.stride_tricks.sliding_window_view(y[a:b], J)               # (n, J)
        chunk = max(1, 2_000_000 // (J * K))
        for c0 in range(0, len(s), chunk):
            idx = s[c0:c0 + chunk] - a
            win = view_v[idx]
            X = np.empty((len(idx), 2 * K))
            X[:, 0::2] = win.mean(axis=2)
            X[:, 1::2] = win.std(axis=2)
            Xs.append(X)
            ys.append(view_y[idx].mean(axis=1))
        ts.append(0.5 * (t[s] + t[s + J - 1]))
        starts.append(s)
        groups.append(grp[s])
    if not Xs:
        return Windows(X=np.zeros((0, 2 * K)), y=np.zeros(0), t_s=np.zeros(0), start=np.zeros(0, np.int64),
                       group=np.zeros(0, np.int64))
    return Windows(X=np.vstack(Xs), y=np.concatenate(ys), t_s=np.concatenate(ts),
                   start=np.concatenate(starts).astype(np.int64), group=np.concatenate(groups).astype(np.int64))


def mean_over_windows(series: np.ndarray, start: np.ndarray, frames_per_window: int) -> np.ndarray:
    """(N,) mean of a per-frame ``series`` (F,) over each window's frames (``start`` (N,), J frames):
    the windowing of ``Windows.y`` applied to another per-frame quantity (e.g. the true rain rate)."""
    x = np.asarray(series, dtype=np.float64)
    start = np.asarray(start, dtype=np.int64)
    if len(start) == 0:
        return np.zeros(0)
    J = int(frames_per_window)
    if start.max() + J > len(x):
        raise DataError(f"mean_over_windows: a window of {J} frames from frame {int(start.max())} runs past the "
                        f"{len(x)} frames of the series")
    view = np.lib.stride_tricks.sliding_window_view(x, J)
    return view[start].mean(axis=1)


def window_features(frame_values: np.ndarray, frame_t: np.ndarray, target: np.ndarray, *, frames_per_window: int,
                    step_frames: int, valid: np.ndarray | None = None, group: np.ndarray | None = None,
                    max_gap_s: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(X (N, 2K), y (N,), t (N,))`` of :func:`compute_windows`."""
    w = compute_windows(frame_values, frame_t, target, frames_per_window=frames_per_window, step_frames=step_frames,
                        valid=valid, group=group, max_gap_s=max_gap_s)
    return w.X, w.y, w.t_s
