"""Synthetic problems for the model-selection tests: windows grouped in constant-rate segments."""

from __future__ import annotations

import numpy as np

from rainfall_core.problem import make_problem

NAMES = ("mean_count", "std_count", "mean_intensity", "std_intensity", "mean_range", "std_range", "mean_mst",
         "std_mst")


def _features(rng: np.random.Generator, y: np.ndarray, seg_offset: np.ndarray) -> np.ndarray:
    """8 lidar-like features, smooth in the rate, with a per-segment offset (each segment's scene
    and sensor state differ a little) and window noise."""
    base = np.log1p(y)
    cols = [40 * base, 6 * np.sqrt(y), 0.3 - 0.02 * base, 0.05 + 0.002 * y ** 0.7, 3.0 + 0.4 * base,
            1.0 + 0.05 * base, 1.2 - 0.08 * base, 0.1 + 0.01 * base]
    scale = np.array([4.0, 1.0, 0.01, 0.004, 0.1, 0.03, 0.03, 0.006])
    X = np.column_stack(cols)
    return X + seg_offset * scale + rng.normal(0, 1, X.shape) * scale * 0.5


def segment_problem(rng: np.random.Generator, train_rates, val_rates, *, windows: int = 30, spread: float = 0.02,
                    regime: bool = False):
    """Training windows from one segment per rate in ``train_rates``, validation windows from
    separate segments at ``val_rates`` (rates never trained on); groups = segment ids.

    Each segment: ``windows`` windows whose targets scatter by ``spread`` (relative) around the
    set point. ``regime``: the count feature changes slope at 10, 20 and 40 mm/h and the
    intensity shifts level (the regime_data of test_moe), so one polynomial cannot follow it.
    """
    def split(rates, prefix):
        X, y, g = [], [], []
        for i, r in enumerate(rates):
            yy = r * (1 + spread * rng.standard_normal(windows))
            yy = np.maximum(yy, 0.05)
            off = rng.normal(0, 1, 8)
            Xi = _features(rng, yy, off)
            if regime:
                knots = np.array([0.0, 10.0, 20.0, 40.0, 80.0])
                levels = np.array([0.0, 10.0, 12.0, 52.0, 56.0])
                Xi[:, 0] = 10 * np.interp(yy, knots, levels) + rng.normal(0, 0.5, windows)
                Xi[:, 2] = np.searchsorted(knots[1:-1], yy, side="right") + rng.normal(0, 0.15, windows)
            X.append(Xi)
            y.append(yy)
            g += [f"{prefix}:{i}"] * windows
        return np.vstack(X), np.concatenate(y), np.array(g)

    Xt, yt, gt = split(train_rates, "train")
    Xv, yv, gv = split(val_rates, "val")
    return make_problem(Xt, yt, Xv, yv, NAMES, group_train=gt, group_val=gv, t_train=np.arange(len(yt), dtype=float),
                        t_val=np.arange(len(yv), dtype=float))


def overfit_problem(rng: np.random.Generator):
    """Two or three tight segments per expert of the paper's depth-2 tree (10 / 20 / 40 mm/h):
    quadratic experts with 45 terms fit their few clusters exactly and extrapolate between them."""
    train = [3.0, 7.0, 12.0, 17.0, 24.0, 33.0, 45.0, 60.0]
    val = [5.0, 9.5, 14.5, 21.0, 28.0, 38.0, 52.0]
    return segment_problem(rng, train, val, windows=25, spread=0.01)


def regime_problem(rng: np.random.Generator):
    """Many segments across 1..75 mm/h whose feature relation changes at 10, 20 and 40 mm/h."""
    train = np.round(np.linspace(1.0, 75.0, 24), 2)
    val = np.round(rng.uniform(2.0, 70.0, 8), 2)
    return segment_problem(rng, train, val, windows=15, spread=0.05, regime=True)
