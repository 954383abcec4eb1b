"""Evaluation of predictions with error probabilities (paper Table I).

RMSE and MAE on all samples (other work in the field reports MAE); the mean log predictive
density of the targets (how much probability the whole predicted distribution, not only its
prediction, puts on the truth: higher is better, in log(1/(mm/h))); RMSE and retention (fraction kept)
after dropping the samples whose error
probability is >= a cutoff (defaults 0.25 and 0.10); the whole RMSE-vs-retention curve; a
calibration table (predicted error probability against the observed rate of misses, a miss
being a target outside the prediction's +-max(rel * y, floor) window); train and validation
splits reported separately.

Where the problem knows more than its noisy target, each split also gets (:func:`reference_scores`):
``truth`` (the same shape as ``metrics``, against the true rain rate in the lidar's volume, which a
simulated session records) and ``reference`` (``floor_rmse``: the target's own error, RMS(target -
truth), or for real data the RMS of the counting noise estimated from the disdrometer's particle
counts; ``excess_rmse = sqrt(max(RMSE^2 - floor^2, 0))``: what the model adds to it; ``source``:
``truth`` or ``counting_noise``). A training RMSE below the floor means the model fits the target's
noise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rainfall_core import settings as S
from rainfall_core.errors import DataError
from rainfall_core.jsonable import finite, finite_list
from rainfall_core.model.mixture import window_bounds

DEFAULT_CUTOFFS: tuple[float, ...] = S.DEFAULT_CUTOFFS
#: Error-probability bins of a calibration table (experiments: ``[evaluation] calibration_bins``).
CALIBRATION_BINS = 10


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


def kept_by_cutoff(error_prob: Any, cutoff: float) -> np.ndarray:
    """(N,) bool: the predictions the model stands behind at ``cutoff`` (error probability below
    it). The others are *uncertain*: the filter drops them, and the page, the 3D view and the live
    page show them as uncertain instead of as a number. NaN (no prediction) is never kept."""
    err = np.asarray(error_prob, dtype=float)
    with np.errstate(invalid="ignore"):
        return err < float(cutoff)


def filter_by_error_prob(y: Any, pred: Any, err: Any, cutoff: float) -> FilterResult:
    """Keep samples with error probability < ``cutoff`` (:func:`kept_by_cutoff`); RMSE and
    retention of the kept ones."""
    y, pred, err = _vectors(y, pred, err, names=("y", "prediction", "error_prob"))
    if y.size == 0:
        raise DataError("cannot filter an empty split (0 samples)")
    keep = kept_by_cutoff(err, cutoff)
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
    """One error-probability bin: its range, sample count, the mean predicted error probability and
    the observed fraction of targets outside the prediction's window (the one calibration
    vocabulary: ``count``, ``mean_error_prob``, ``observed_outside``, in every JSON too)."""

    lo: float
    hi: float
    count: int
    mean_error_prob: float
    observed_outside: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("mean_error_prob", "observed_outside"):
            d[k] = None if math.isnan(d[k]) else d[k]
        return d


def calibration_table(y: Any, pred: Any, err: Any, bins: int = CALIBRATION_BINS, *,
                      window_rel: float = S.WINDOW_REL.default, window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default,
                      support: tuple[float, float] = S.SUPPORT_MMH.default) -> list[CalibrationRow]:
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
        rows.append(CalibrationRow(lo=float(edges[b]), hi=float(edges[b + 1]), count=n,
                                   mean_error_prob=float(np.mean(err[sel])) if n else math.nan,
                                   observed_outside=float(np.mean(miss[sel])) if n else math.nan))
    return rows


def evaluate(model: Any, problem: Any, cutoffs: tuple[float, ...] = DEFAULT_CUTOFFS, *,
             bins: int = CALIBRATION_BINS) -> dict[str, Any]:
    """Score a fitted model on both splits of a regression problem, in the one schema.

    Args:
        model: a fitted ``MixtureOfExperts``.
        problem: a ``RegressionProblem`` whose feature names equal the model's.
        cutoffs: error-probability cutoffs.
        bins: calibration bins.
    Returns:
        ``{"model": {depth, thresholds, feature_names}, "train": ..., "val": ...}``, JSON-able; each
        split is :func:`score_split`'s ``{"metrics", "retention", "calibration"}`` (the per-split
        schema of the experiments' results.json; an empty split has ``n`` 0 and null scores).
    """
    check_features(model, problem)
    result: dict[str, Any] = {"model": {"depth": model.depth, "thresholds": list(model.thresholds),
                                        "feature_names": list(model.feature_names_)}}
    for split in ("train", "val"):
        X, y = problem.split(split)
        result[split] = score_model(model, X, y, cutoffs=cutoffs, bins=bins,
                                    truth=getattr(problem, f"truth_{split}", None),
                                    target_noise=getattr(problem, f"target_noise_{split}", None))[0]
    return result


def score_model(model: Any, X: np.ndarray, y: np.ndarray, *, cutoffs: tuple[float, ...],
                bins: int = CALIBRATION_BINS, truth: np.ndarray | None = None,
                target_noise: np.ndarray | None = None) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """:func:`score_split` of a fitted model's posterior on ``X`` (N, F) against ``y`` (N,) mm/h,
    with the model's window and support (and the ``truth`` / ``reference`` blocks when ``truth``
    or ``target_noise`` (N,) are given); also returns the predictions and error probabilities (N,)."""
    y = np.asarray(y, float).reshape(-1)
    if len(y):
        post = model.posterior(X)
        pred, err = np.asarray(post.prediction, float), np.asarray(post.error_prob, float)
        pit = pit_values(y, post.expert_weights, post.expert_means, post.expert_stds, support=model.support)
        log_density = post.log_pdf(y)
    else:
        pred, err, pit, log_density = np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0)
    scores = score_split(y, pred, err, pit, cutoffs=cutoffs, bins=bins, window_rel=model.window_rel,
                         window_floor_mmh=model.window_floor_mmh, support=model.support, log_density=log_density,
                         truth=truth, target_noise=target_noise)
    return scores, pred, err


@dataclass(frozen=True, eq=False)
class EvaluationPoints:
    """Target, prediction and error probability of every window of a problem, training rows first.

    Arrays (N,): ``target_mmh``, ``prediction_mmh`` (mm/h), ``error_prob``; ``split`` holds
    "train"/"val"; ``t_s`` the window times (s) when the problem has them for both splits, else None.
    """

    target_mmh: np.ndarray
    prediction_mmh: np.ndarray
    error_prob: np.ndarray
    split: np.ndarray
    t_s: np.ndarray | None

    def select(self, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(target, prediction, error_prob) of ``"train"``, ``"val"`` or ``"all"``."""
        if split == "all":
            return self.target_mmh, self.prediction_mmh, self.error_prob
        keep = self.split == split
        return self.target_mmh[keep], self.prediction_mmh[keep], self.error_prob[keep]


def evaluation_points(model: Any, problem: Any) -> EvaluationPoints:
    """A fitted model's prediction and error probability on every training and validation window
    of ``problem`` (a ``RegressionProblem`` with the model's features: DataError otherwise)."""
    check_features(model, problem)
    X = np.vstack([problem.X_train, problem.X_val])
    pred, err = model.predict(X)
    t = None
    if problem.t_train is not None and problem.t_val is not None:
        t = np.concatenate([problem.t_train, problem.t_val])
    return EvaluationPoints(
        target_mmh=np.concatenate([problem.y_train, problem.y_val]),
        prediction_mmh=np.asarray(pred, dtype=float), error_prob=np.asarray(err, dtype=float),
        split=np.array(["train"] * len(problem.y_train) + ["val"] * len(problem.y_val)), t_s=t)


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


# ------------------------------------------------------- the experiments' schema (results.json)
# One JSON schema of a split's scores: ``metrics`` (:func:`split_metrics`), ``retention``
# (:func:`retention_json`) and ``calibration`` (:func:`calibration_json` with the PIT coverage of
# :func:`coverage_json`); :func:`score_split` gives all three. The experiment reports and figures
# read only these.


def split_metrics(y: np.ndarray, pred: np.ndarray, err: np.ndarray, cutoffs: tuple[float, ...], *,
                  log_density: np.ndarray | None = None) -> dict[str, Any]:
    """RMSE of all samples and of those below each error-probability cutoff (Table I's cells),
    MAE, and the mean log predictive density ``lpd`` (when ``log_density`` (N,) = log p(y_n | x_n)
    is given; else None). Cutoffs are keyed by :func:`cutoff_key`."""
    n = len(y)
    out: dict[str, Any] = {"n": int(n), "rmse": finite(rmse(y, pred)) if n else None,
                           "mae": finite(mae(y, pred)) if n else None,
                           "lpd": finite(float(np.mean(log_density))) if n and log_density is not None else None,
                           "mean_error_prob": finite(float(np.mean(err))) if n else None, "cutoffs": {}}
    for c in cutoffs:
        if len(y) == 0:
            out["cutoffs"][cutoff_key(c)] = {"rmse": None, "retention": None, "n_kept": 0}
            continue
        r = filter_by_error_prob(y, pred, err, c)
        out["cutoffs"][cutoff_key(c)] = {"rmse": finite(r.rmse) if r.n_kept else None,
                                         "retention": finite(r.retention), "n_kept": int(r.n_kept)}
    return out


def cutoff_key(c: float) -> str:
    return f"{c:g}"


def retention_json(y: np.ndarray, pred: np.ndarray, err: np.ndarray) -> dict[str, list]:
    """RMSE of the samples kept vs the fraction kept, as error-probability cutoffs vary."""
    if len(y) == 0:
        return {"cutoffs": [], "rmse": [], "retention": []}
    c = retention_curve(y, pred, err)
    return {"cutoffs": finite_list(c.cutoffs), "rmse": finite_list(c.rmse), "retention": finite_list(c.retention)}


def calibration_json(y: np.ndarray, pred: np.ndarray, err: np.ndarray, *, bins: int,
                     window_rel: float = S.WINDOW_REL.default, window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default,
                     support: tuple[float, float] = S.SUPPORT_MMH.default) -> dict[str, Any]:
    """Predicted error probability per bin vs the observed fraction of targets outside the window.

    The window is the model's own (+-max(window_rel * prediction, window_floor_mmh), shifted
    into the support), so a calibrated model has observed == predicted in every bin.

    Returns:
        ``{"window": {...}, "bins": [{"lo", "hi", "count", "mean_error_prob", "observed_outside"}]}``;
        rates are None for empty bins.
    """
    window = {"rel": window_rel, "floor_mmh": window_floor_mmh, "support": list(support)}
    if len(y) == 0:
        return {"window": window, "bins": []}
    rows = calibration_table(y, pred, err, bins=bins, window_rel=window_rel, window_floor_mmh=window_floor_mmh,
                             support=support)
    bins_json = [r.to_dict() for r in rows]
    # Expected calibration error: |observed - predicted| per bin, weighted by the bin's share.
    n = sum(r.count for r in rows)
    ece = sum(r.count * abs(r.observed_outside - r.mean_error_prob) for r in rows if r.count) / n
    lo, hi = window_bounds(np.asarray(pred, float), rel=window_rel, floor=window_floor_mmh, support=support)
    y = np.asarray(y, float)
    outside = float(np.mean((y < lo) | (y > hi)))
    return {"window": window, "bins": bins_json, "ece": float(ece),
            "mean_error_prob": float(np.mean(err)), "observed_outside": outside}


def pit_values(y: np.ndarray, weights: np.ndarray, means: np.ndarray, stds: np.ndarray, *,
               support: tuple[float, float]) -> np.ndarray:
    """Probability integral transform: the predictive CDF of each sample at its target.

    The predictive distribution is the mixture of the experts' Gaussians, each renormalised on
    the support (as the model does). For a calibrated predictive distribution the values are
    uniform on [0, 1]; this checks the whole distribution, not only the +-window mass.

    Args:
        y: (N,) targets, mm/h. weights, means, stds: (N, M) expert weights (rows sum to 1),
            means and standard deviations (mm/h).
    Returns:
        (N,) values in [0, 1].
    """
    from scipy.special import ndtr

    lo, hi = support
    y = np.asarray(y, float)[:, None]
    c_lo, c_hi = ndtr((lo - means) / stds), ndtr((hi - means) / stds)
    mass = np.maximum(c_hi - c_lo, 1e-300)
    cdf = np.clip((ndtr((np.clip(y, lo, hi) - means) / stds) - c_lo) / mass, 0.0, 1.0)
    return np.clip(np.sum(weights * cdf, axis=1), 0.0, 1.0)


COVERAGE_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def coverage_json(pit: np.ndarray) -> dict[str, Any]:
    """Observed coverage of the central predictive intervals at ``COVERAGE_LEVELS``, and a
    10-bin PIT histogram. A target lies in the central p interval iff |PIT - 0.5| <= p / 2."""
    pit = np.asarray(pit, float)
    if pit.size == 0:
        return {"coverage": {"nominal": list(COVERAGE_LEVELS), "observed": []}, "pit_histogram": []}
    observed = [float(np.mean(np.abs(pit - 0.5) <= p / 2 + 1e-12)) for p in COVERAGE_LEVELS]
    hist = np.histogram(pit, bins=10, range=(0.0, 1.0))[0]
    return {"coverage": {"nominal": list(COVERAGE_LEVELS), "observed": observed},
            "pit_histogram": [int(v) for v in hist]}


def reference_scores(y: np.ndarray, pred: np.ndarray, err: np.ndarray, *, cutoffs: tuple[float, ...],
                     truth: np.ndarray | None = None, target_noise: np.ndarray | None = None) -> dict[str, Any]:
    """The ``truth`` and ``reference`` blocks of one split (module docstring); ``{}`` without either.

    Args:
        y, pred, err: (N,) targets, predictions (mm/h) and error probabilities.
        truth: (N,) true rain rate per window (mm/h), or None.
        target_noise: (N,) estimated standard deviation of each target (mm/h), or None; used only
            without ``truth``.
    """
    y = np.asarray(y, float)
    pred = np.asarray(pred, float)
    out: dict[str, Any] = {}
    if truth is not None:
        truth = np.asarray(truth, float)
        out["truth"] = split_metrics(truth, pred, err, cutoffs)
        floor = float(np.sqrt(np.mean((y - truth) ** 2))) if len(y) else None
        source = "truth"
    elif target_noise is not None:
        noise = np.asarray(target_noise, float)
        floor = float(np.sqrt(np.mean(noise ** 2))) if len(y) else None
        source = "counting_noise"
    else:
        return out
    fit = float(np.sqrt(np.mean((y - pred) ** 2))) if len(y) else None
    excess = None if floor is None or fit is None else math.sqrt(max(fit ** 2 - floor ** 2, 0.0))
    out["reference"] = {"source": source, "floor_rmse": floor, "excess_rmse": excess}
    return out


def score_split(y: np.ndarray, pred: np.ndarray, err: np.ndarray, pit: np.ndarray, *,
                cutoffs: tuple[float, ...], bins: int, window_rel: float, window_floor_mmh: float,
                support: tuple[float, float], log_density: np.ndarray | None = None,
                truth: np.ndarray | None = None, target_noise: np.ndarray | None = None) -> dict[str, Any]:
    """Every score of one split in the one schema: ``{"metrics", "retention", "calibration"}``.

    Args:
        y, pred, err, pit: (N,) targets, predictions (mm/h), error probabilities and PIT values
            (:func:`pit_values`); N may be 0.
        cutoffs, bins: error-probability cutoffs; calibration bins.
        window_rel, window_floor_mmh, support: the model's error window and support.
        log_density: (N,) log predictive density of each target (``metrics["lpd"]``), if known.
        truth, target_noise: (N,) true rate / the target's noise, if known: adds the ``truth``
            and ``reference`` blocks (:func:`reference_scores`).
    """
    return {"metrics": split_metrics(y, pred, err, cutoffs, log_density=log_density),
            "retention": retention_json(y, pred, err),
            "calibration": {**calibration_json(y, pred, err, bins=bins, window_rel=window_rel,
                                               window_floor_mmh=window_floor_mmh, support=support),
                            **coverage_json(pit)},
            **reference_scores(y, pred, err, cutoffs=cutoffs, truth=truth, target_noise=target_noise)}

