"""Where to evaluate a mixture so that a drawing of it shows the model's own numbers, and exact
quantiles of the mixture.

An expert of a well-fed segment can be narrow (a standard deviation of a few tenths of a mm/h):
on an even 1 mm/h grid its peak falls between two grid points and the drawn mixture peaks
somewhere else (a broad expert's 8 mm/h) while the prediction sits at the narrow one's 4.1 mm/h.
:func:`adaptive_grid` therefore puts points densely around every live component (a quarter of
its standard deviation apart over +-6 standard deviations), plus an even grid over the shown
range and the points a panel marks (prediction, its window, the target), so the curve is right
at any zoom. :func:`mixture_quantiles` inverts the mixture's CDF (each component renormalized
on the support, as :mod:`rainfall_core.model.mixture` defines it) by bisection: no grid at all.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import ndtr

from rainfall_core.model.mixture import support_log_mass

#: Points per live component (over +-MODE_HALF_WIDTH standard deviations: 0.25 sd apart).
POINTS_PER_COMPONENT = 49
MODE_HALF_WIDTH = 6.0
#: Even points over the shown range (or the support).
BASE_POINTS = 240
#: Components lighter than this are not worth points of their own.
MIN_WEIGHT = 1e-4


def adaptive_grid(weights: np.ndarray, means: np.ndarray, stds: np.ndarray, support: tuple[float, float], *,
                  view: tuple[float, float] | None = None, marks: Sequence[float] = (),
                  base_points: int = BASE_POINTS, per_component: int = POINTS_PER_COMPONENT) -> np.ndarray:
    """(G,) increasing rain rates (mm/h) inside ``support`` to evaluate one mixture on.

    Args:
        weights, means, stds: (M,) the mixture's components (weights sum to 1; mm/h).
        support: (lo, hi) of the model, mm/h.
        view: the range to cover evenly (default: the support).
        marks: extra points (prediction, window bounds, target); non-finite ones are ignored.
    """
    lo, hi = float(support[0]), float(support[1])
    v0, v1 = (lo, hi) if view is None else (max(lo, float(view[0])), min(hi, float(view[1])))
    parts = [np.linspace(v0, v1, max(2, int(base_points)))]
    offsets = np.linspace(-MODE_HALF_WIDTH, MODE_HALF_WIDTH, int(per_component))
    w, m, s = (np.asarray(a, dtype=np.float64).ravel() for a in (weights, means, stds))
    for k in np.flatnonzero(w > MIN_WEIGHT):
        parts.append(m[k] + s[k] * offsets)
    parts.append(np.asarray([x for x in marks if np.isfinite(x)], dtype=np.float64))
    grid = np.unique(np.concatenate(parts))
    return grid[(grid >= lo) & (grid <= hi)]


def mixture_cdf(y: np.ndarray, weights: np.ndarray, means: np.ndarray, stds: np.ndarray,
                support: tuple[float, float]) -> np.ndarray:
    """P(Y <= y_n) of each sample's support-renormalized mixture: y (N,), components (N, M) -> (N,)."""
    lo, hi = support
    y = np.clip(np.asarray(y, dtype=np.float64), lo, hi)
    z = np.exp(support_log_mass(means, stds, support))
    a = ndtr((lo - means) / stds)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(z > 0, (ndtr((y[:, None] - means) / stds) - a) / z, 0.0)
    return np.clip(np.sum(weights * np.clip(frac, 0.0, 1.0), axis=1), 0.0, 1.0)


def mixture_quantiles(weights: np.ndarray, means: np.ndarray, stds: np.ndarray, support: tuple[float, float],
                      qs: Sequence[float], *, tol_mmh: float = 1e-4) -> tuple[np.ndarray, ...]:
    """The ``qs`` quantiles of each sample's mixture (components (N, M)); one (N,) array per q, mm/h,
    to within ``tol_mmh`` (bisection on the exact CDF)."""
    lo, hi = float(support[0]), float(support[1])
    n = np.asarray(weights).shape[0]
    iterations = int(np.ceil(np.log2(max(hi - lo, tol_mmh) / tol_mmh))) + 1
    out = []
    for q in qs:
        a, b = np.full(n, lo), np.full(n, hi)
        for _ in range(iterations):
            mid = 0.5 * (a + b)
            below = mixture_cdf(mid, weights, means, stds, support) < q
            a = np.where(below, mid, a)
            b = np.where(below, b, mid)
        out.append(0.5 * (a + b))
    return tuple(out)
