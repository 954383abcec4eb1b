"""Evaluation of predictions with error probabilities (paper Table I).

RMSE and MAE on all samples (other work in the field reports MAE); the mean log predictive
density of the targets (how much probability the whole predicted distribution, not only its
prediction, puts on the truth: higher is better, in log(1/(mm/h))); RMSE and retention (fraction kept)
after dropping the samples whose error
probability is >= a cutoff (defaults 0.25 and 0.10); the whole RMSE-vs-retention curve; a
calibration table (predicted error probability against the observed rate of misses, a miss
being a target outside the prediction's +-max(rel * y, floor) window); train and validation
splits reported separately.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rainfall_core import settings as S
from rainfall_core.errors import DataError
from rainfall_core.model.mixture import window_bounds

DEFAULT_CUTOFFS: tuple[float, ...] = S.DEFAULT_CUTOFFS


def _vectors(*arrays: Any, names: tuple[str, ...]) -> list[np.ndarray]:
    out = [np.asarray(a, dtype=np.float64).reshape(-1) for a in arrays]
    n = out[0].shape[0]
    for a, name in zip(out, names):
        if a.shape[0] != n:
            raise DataError(f"{name} has {a.shape[0]} values, expected {n} (same as {names[0]})")
        if not np.all(np.isfinite(a)):
            raise DataError(f"{name} has a non-finite value")
    return out


def rmse(y: Any, yhat: Any) -> float:
    """Root mean squared error, mm/h. An empty input raises DataError."""
    y, yhat = _vectors(y, yhat, names=("y", "yhat"))
    if y.size == 0:
        raise DataError("cannot compute an RMSE of an empty split (0 samples)")
    return float(np.sqrt(np.mean((y - yhat) ** 2)))


def mae(y: Any, yhat: Any) -> float:
    """Mean absolute error, mm/h. An empty input raises DataError."""
    y, yhat = _vectors(y, yhat, names=("y", "yhat"))
    if y.size == 0:
        raise DataError("cannot compute an MAE of an empty split (0 samples)")
    return float(np.mean(np.abs(y - yhat)))


@dataclass(frozen=True)
class FilterResult:
    """Samples with error probability < cutoff: their RMSE (nan if none kept) and retention."""

    cutoff: float
    rmse: float
    retention: float
    n_kept: int
    n: int

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rmse"] = None if math.isnan(self.rmse) else self.rmse
        return d


def filter_by_error_prob(y: Any, pred: Any, err: Any, cutoff: float) -> FilterResult:
    """Keep samples with error probability < ``cutoff``; RMSE and retention of the kept ones."""
    y, pred, err = _vectors(y, pred, err, names=("y", "prediction", "error_prob"))
    if y.size == 0:
        raise DataError("cannot filter an empty split (0 samples)")
    keep = err < cutoff
    n_kept = int(np.count_nonzero(keep))
    value = float(np.sqrt(np.mean((y[keep] - pred[keep]) ** 2))) if n_kept else math.nan
    return FilterResult(cutoff=float(cutoff), rmse=value, retention=n_kept / y.size, n_kept=n_kept, n=int(y.size))


@dataclass(frozen=True)
class RetentionCurve:
    """RMSE of the kept samples as the error-probability cutoff sweeps over all its values.

    Entry i keeps the samples with error probability <= cutoffs[i] (cutoffs ascending, the
    distinct error probabilities), so retention rises to 1 at the last entry.
    """

    cutoffs: np.ndarray
    rmse: np.ndarray
    retention: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {"cutoffs": self.cutoffs.tolist(), "rmse": self.rmse.tolist(), "retention": self.retention.tolist()}


def retention_curve(y: Any, pred: Any, err: Any) -> RetentionCurve:
    """The RMSE-vs-retention curve (one point per distinct error probability)."""
    y, pred, err = _vectors(y, pred, err, names=("y", "prediction", "error_prob"))
    if y.size == 0:
        raise DataError("cannot compute a retention curve of an empty split (0 samples)")
    order = np.argsort(err, kind="stable")
    e = err[order]
    sq = np.cumsum((y[order] - pred[order]) ** 2)
    # last index of each run of equal error probabilities
    last = np.flatnonzero(np.r_[e[1:] != e[:-1], True])
    n_kept = last + 1
    return RetentionCurve(cutoffs=e[last], rmse=np.sqrt(sq[last] / n_kept), retention=n_kept / y.size)


@dataclass(frozen=True)
class CalibrationRow:
    """One error-probability bin: its range, sample count, mean predicted and observed miss rate."""

    lo: float
    hi: float
    n: int
    mean_error_prob: float
    observed_miss_rate: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("mean_error_prob", "observed_miss_rate"):
            d[k] = None if math.isnan(d[k]) else d[k]
        return d


def calibration_table(y: Any, pred: Any, err: Any, bins: int = 10, *, window_rel: float = S.WINDOW_REL.default,
                      window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default,
                      support: tuple[float, float] = S.SUPPORT_MMH) -> list[CalibrationRow]:
    """Predicted error probability vs how often the target really falls outside the window.

    Args:
        y, pred, err: (N,) targets, predictions (mm/h) and error probabilities.
        bins: equal-width bins over [0, 1].
        window_rel, window_floor_mmh, support: the model's window settings.
    Returns:
        ``bins`` rows (empty bins have n = 0 and nan rates).
    """
    y, pred, err = _vectors(y, pred, err, names=("y", "prediction", "error_prob"))
    if y.size == 0:
        raise DataError("cannot build a calibration table of an empty split (0 samples)")
    if bins < 1:
        raise DataError(f"bins must be >= 1, got {bins}")
    lo, hi = window_bounds(pred, rel=window_rel, floor=window_floor_mmh, support=support)
    miss = (y < lo) | (y > hi)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, err, side="right") - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        sel = which == b
        n = int(np.count_nonzero(sel))
        rows.append(CalibrationRow(lo=float(edges[b]), hi=float(edges[b + 1]), n=n,
                                   mean_error_prob=float(np.mean(err[sel])) if n else math.nan,
                                   observed_miss_rate=float(np.mean(miss[sel])) if n else math.nan))
    return rows


def split_report(y: np.ndarray, pred: np.ndarray, err: np.ndarray, *, cutoffs: tuple[float, ...] = DEFAULT_CUTOFFS,
                 window_rel: float = S.WINDOW_REL.default, window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default,
                 support: tuple[float, float] = S.SUPPORT_MMH, curve: bool = False,
                 log_density: np.ndarray | None = None) -> dict[str, Any]:
    """JSON-able figures of one split: n, rmse, mae, mean log predictive density (``lpd``, when
    ``log_density`` (N,) = log p(y_n | x_n) is given, else None), mean error probability,
    per-cutoff filter results, calibration table and (``curve=True``) the retention curve."""
    out: dict[str, Any] = {
        "n": int(len(y)),
        "rmse": rmse(y, pred),
        "mae": mae(y, pred),
        "lpd": None if log_density is None else float(np.mean(log_density)),
        "mean_error_prob": float(np.mean(err)),
        "cutoffs": [filter_by_error_prob(y, pred, err, c).to_dict() for c in cutoffs],
        "calibration": [r.to_dict() for r in calibration_table(
            y, pred, err, window_rel=window_rel, window_floor_mmh=window_floor_mmh, support=support)],
    }
    if curve:
        out["retention_curve"] = retention_curve(y, pred, err).to_dict()
    return out


def evaluate(model: Any, problem: Any, cutoffs: tuple[float, ...] = DEFAULT_CUTOFFS, *,
             curve: bool = False) -> dict[str, Any]:
    """Evaluate a fitted model on both splits of a regression problem.

    Args:
        model: a fitted ``MixtureOfExperts``.
        problem: a ``RegressionProblem`` whose feature names equal the model's.
        cutoffs: error-probability cutoffs.
        curve: include the retention curve of each split.
    Returns:
        ``{"train": {...}, "val": {...} or None (empty split), "model": {...}}``, JSON-able.
    """
    check_features(model, problem)
    result: dict[str, Any] = {"model": {"depth": model.depth, "thresholds": list(model.thresholds),
                                        "feature_names": list(model.feature_names_)}}
    for split in ("train", "val"):
        X, y = problem.split(split)
        if len(y) == 0:
            result[split] = None
            continue
        post = model.posterior(X)
        result[split] = split_report(y, post.prediction, post.error_prob, cutoffs=cutoffs,
                                     window_rel=model.window_rel, window_floor_mmh=model.window_floor_mmh,
                                     support=model.support, curve=curve, log_density=post.log_pdf(y))
    return result


def check_features(model: Any, problem: Any) -> None:
    """DataError unless the problem's feature columns are exactly the model's, in order."""
    have, want = tuple(problem.feature_names), tuple(model.feature_names_)
    if have != want:
        missing = [n for n in want if n not in have]
        extra = [n for n in have if n not in want]
        detail = []
        if missing:
            detail.append(f"missing {', '.join(missing)}")
        if extra:
            detail.append(f"unexpected {', '.join(extra)}")
        if not detail:
            detail.append("same names in a different order")
        raise DataError(f"{getattr(problem, 'origin', 'problem')}: features differ from the model's "
                        f"({'; '.join(detail)}); the model expects {', '.join(want)}")
