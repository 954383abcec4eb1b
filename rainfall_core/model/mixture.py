"""The 1-D mixture of Gaussians an expert tree outputs, on a bounded support.

Each expert m gives N(mu_m, sigma_m^2); the mixture is sum_m P_m N_m(y) / Z_m on the support
[lo, hi] (mm/h), where Z_m is the mass of component m on the support, so each component is
renormalized there (rain rates are never negative).

Prediction and error probability (the paper, Sec. III): every local maximum of the mixture pdf on the
support is a candidate, including a maximum at an edge of the support (a mixture that decreases
from 0 mm/h); its mass is the integral over the window +-max(rel * y, floor) around it, shifted to
lie inside the support; the prediction is the candidate with the largest mass and the error
probability is 1 - that mass. Masses come from normal CDFs.

Two refinements of the paper's rule (both only decide between candidates that hold the same mass,
so the error probability changes by at most :data:`MASS_TIE_TOL`):

- An edge is a candidate only where it is a genuine maximum of its window: because windows are
  shifted inside the support, an interior maximum closer than ``floor`` to the edge has exactly
  the edge's window (0..10 mm/h at floor 5). When such a maximum is higher than the edge, the
  edge is dropped: it is the tail of that peak (or of a faint component far below 0), not a
  maximum of its own. Without this, a sharp 5 mm/h peak beside any faint wide component tied
  with the edge at 0 and ``argmax`` returned 0 mm/h.
- Candidates whose masses are within :data:`MASS_TIE_TOL` of the largest count as equal; among
  them the one with the highest density wins. Otherwise a faint broad bump whose window also
  covers the dominant peak wins by a hair and the prediction sits up to a window off the mode.

The modes are found directly in 1-D, vectorized over samples, without a grid: searches start
from each component mean (clipped to the support), from the midpoint of each pair of
overlapping neighbouring components, and, for a component whose search was pulled away to
another maximum, once more from its far flank. Each search climbs with Newton steps where the
pdf is concave and stretched mean-shift steps elsewhere, strides capped by the local scale; a
step that lowered the pdf is replaced by the plain mean-shift step (which never lowers it). The
two support edges are candidates when the pdf's slope points out of the support. Duplicates are
merged and each distinct candidate is checked (zero slope, not a minimum).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import log_ndtr, ndtr

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# Below this a component's mass on the support is computed in log space (direct CDF differences
# would underflow: it happens once a mean lies ~35 standard deviations outside the support).
_TINY = 1e-280


def log_interval_prob(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """log(Phi(b) - Phi(a)) for standardized bounds a <= b, accurate far in the tails."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    flip = a > 0
    lo = np.where(flip, -b, a)
    hi = np.where(flip, -a, b)
    out = np.empty(lo.shape)
    tail = hi <= 0
    if np.any(tail):
        lh, ll = log_ndtr(hi[tail]), log_ndtr(lo[tail])
        with np.errstate(divide="ignore"):
            out[tail] = lh + np.log1p(-np.exp(ll - lh))
    mid = ~tail
    if np.any(mid):
        with np.errstate(divide="ignore"):
            out[mid] = np.log(ndtr(hi[mid]) - ndtr(lo[mid]))
    return out


def interval_prob(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Phi(b) - Phi(a) (a <= b), mirrored so that right tails keep their relative accuracy."""
    flip = a > 0
    return np.where(flip, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a))


def support_log_mass(means: np.ndarray, stds: np.ndarray, support: tuple[float, float]) -> np.ndarray:
    """log Z_m: log of each component's mass on the support, same shape as ``means``."""
    lo, hi = support
    return log_interval_prob((lo - means) / stds, (hi - means) / stds)


def window_bounds(center: np.ndarray, *, rel: float, floor: float,
                  support: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The +-max(rel * y, floor) window around ``center``, shifted to lie inside the support.

    At 1 mm/h with floor 5 the window is 0..10, not -4..6 clipped to 0..6. A window wider than
    the support is the whole support.
    """
    lo_s, hi_s = support
    c = np.asarray(center, dtype=np.float64)
    half = np.maximum(rel * np.abs(c), floor)
    lo = c - half
    hi = c + half
    below = lo < lo_s
    lo = np.where(below, lo_s, lo)
    hi = np.where(below, lo_s + 2.0 * half, hi)
    above = hi > hi_s
    hi = np.where(above, hi_s, hi)
    lo = np.where(above, hi_s - 2.0 * half, lo)
    return np.maximum(lo, lo_s), np.minimum(hi, hi_s)


def window_mass(lo: np.ndarray, hi: np.ndarray, weights: np.ndarray, means: np.ndarray, stds: np.ndarray,
                log_z: np.ndarray) -> np.ndarray:
    """Mixture mass in [lo, hi].

    Args:
        lo, hi: (...,) window bounds (inside the support).
        weights, means, stds, log_z: (..., M) component weights, parameters and log support mass.
    Returns:
        (...,) mass in [0, 1].
    """
    a = (lo[..., None] - means) / stds
    b = (hi[..., None] - means) / stds
    z = np.exp(log_z)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = interval_prob(a, b) / z
    tiny = z < _TINY
    if np.any(tiny):
        frac = np.where(tiny, 0.0, frac)
        frac[tiny] = np.exp(log_interval_prob(a[tiny], b[tiny]) - np.broadcast_to(log_z, a.shape)[tiny])
    frac = np.clip(frac, 0.0, 1.0)
    return np.clip(np.sum(weights * frac, axis=-1), 0.0, 1.0)


def component_pdfs(grid: np.ndarray, weights: np.ndarray, means: np.ndarray, stds: np.ndarray,
                   support: tuple[float, float], log_z: np.ndarray | None = None) -> np.ndarray:
    """Weighted, support-renormalized component densities.

    Args:
        grid: (G,) rain rates, mm/h.
        weights, means, stds: (N, M).
    Returns:
        (N, M, G) densities in 1/(mm/h); zero outside the support.
    """
    grid = np.asarray(grid, dtype=np.float64)
    if log_z is None:
        log_z = support_log_mass(means, stds, support)
    z = (grid[None, None, :] - means[..., None]) / stds[..., None]
    logpdf = -0.5 * z * z - np.log(stds)[..., None] - _LOG_SQRT_2PI - log_z[..., None]
    with np.errstate(divide="ignore"):
        out = np.exp(logpdf + np.log(weights)[..., None])
    inside = (grid >= support[0]) & (grid <= support[1])
    return np.where(inside[None, None, :], out, 0.0)


def log_pdf_at(y: np.ndarray, weights: np.ndarray, means: np.ndarray, stds: np.ndarray,
               support: tuple[float, float], log_z: np.ndarray | None = None) -> np.ndarray:
    """log p(y_n) of each sample's support-renormalized mixture at its own point y_n.

    Args:
        y: (N,) rain rates, mm/h; values outside the support are clipped onto it (a target just
            above the support would otherwise score -inf and hide every other difference).
        weights, means, stds: (N, M).
    Returns:
        (N,) log density in log(1/(mm/h)); finite (log-sum-exp over the living components).
    """
    y = np.clip(np.asarray(y, dtype=np.float64), support[0], support[1])
    if log_z is None:
        log_z = support_log_mass(means, stds, support)
    z = (y[:, None] - means) / stds
    with np.errstate(divide="ignore"):
        terms = np.log(weights) - 0.5 * z * z - np.log(stds) - _LOG_SQRT_2PI - log_z
    top = np.max(terms, axis=1)
    return top + np.log(np.sum(np.exp(terms - top[:, None]), axis=1))


#: Gauss-Legendre nodes of the quadrature of :func:`truncated_moments` for wide components.
_MOMENT_QUADRATURE_NODES = 64


@functools.lru_cache(maxsize=4)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights on [-1, 1] (computed once: ``leggauss`` solves an eigenproblem, ~1.5 ms,
    about half of a one-row posterior)."""
    nodes, weights = np.polynomial.legendre.leggauss(n)
    nodes.setflags(write=False)
    weights.setflags(write=False)
    return nodes, weights


def truncated_moments(weights: np.ndarray, means: np.ndarray, stds: np.ndarray, log_z: np.ndarray,
                      support: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the support-renormalized mixture: (N, M) inputs -> ((N,), (N,))."""
    lo, hi = support
    alpha = (lo - means) / stds
    beta = (hi - means) / stds
    log_pa = -0.5 * alpha * alpha - _LOG_SQRT_2PI - log_z
    log_pb = -0.5 * beta * beta - _LOG_SQRT_2PI - log_z
    ra, rb = np.exp(log_pa), np.exp(log_pb)
    # alpha*phi(alpha): the support bounds are finite, so no inf * 0 here.
    d1 = ra - rb
    d2 = alpha * ra - beta * rb
    m_c = means + stds * d1
    v_c = stds * stds * (1.0 + d2 - d1 * d1)
    # The closed form cancels catastrophically for a component much wider than the support (an
    # expert extrapolating far outside its data); there the renormalized component is smooth on
    # the support and Gauss-Legendre quadrature is accurate.
    wide = stds > (hi - lo)
    if np.any(wide):
        nodes, gw = _gauss_legendre(_MOMENT_QUADRATURE_NODES)
        u = 0.5 * (hi - lo) * (nodes + 1.0) + lo  # (Q,)
        mu_w, sd_w = means[wide][:, None], stds[wide][:, None]
        logd = -0.5 * ((u - mu_w) / sd_w) ** 2
        dens = np.exp(logd - logd.max(axis=1, keepdims=True)) * gw
        total = dens.sum(axis=1)
        mq = (dens * u).sum(axis=1) / total
        m_c[wide] = mq
        v_c[wide] = (dens * (u - mq[:, None]) ** 2).sum(axis=1) / total
    m_c = np.clip(m_c, lo, hi)
    v_c = np.clip(v_c, 0.0, 0.25 * (hi - lo) ** 2)  # no distribution on [lo, hi] has more
    mean = np.sum(weights * m_c, axis=-1)
    second = np.sum(weights * (v_c + m_c * m_c), axis=-1)
    return mean, np.sqrt(np.maximum(second - mean * mean, 0.0))


@dataclass(frozen=True)
class MixtureSummary:
    """Prediction-related results for N mixtures with C candidate modes each.

    Attributes:
        prediction: (N,) mm/h.  error_prob: (N,) in [0, 1].
        window_lo, window_hi: (N,) the prediction's window.
        candidates: (N, C) candidate positions (mm/h), sorted per row.
        candidate_mass: (N, C) windowed mass of each candidate (0 where not valid).
        candidate_valid: (N, C) bool: a distinct local maximum (duplicates marked False).
        mean, std: (N,) moments of the support-renormalized mixture.
    """

    prediction: np.ndarray
    error_prob: np.ndarray
    window_lo: np.ndarray
    window_hi: np.ndarray
    candidates: np.ndarray
    candidate_mass: np.ndarray
    candidate_valid: np.ndarray
    mean: np.ndarray
    std: np.ndarray


def _derivatives(y: np.ndarray, c: np.ndarray, means: np.ndarray, inv_var: np.ndarray, *, with_sum: bool = False):
    """Slope and curvature terms of the mixture pdf at points y (A,), mixtures given as (M, A).

    The component axis comes first: reductions over a short leading axis are elementwise
    operations over A, much faster than reductions along a short last axis.

    With r_m = exp(c_m - (y - mu_m)^2 / (2 sigma_m^2) - mx), c_m = ln(w_m / Z_m) - ln sigma_m, and
    p(y) proportional to exp(mx) sum r: returns (logp, g, h, s) where g = sum r (mu - y)/sigma^2 is
    proportional to p'(y), h = sum r ((y-mu)^2/sigma^2 - 1)/sigma^2 to p''(y), and s = sum r/sigma^2
    is the mean-shift denominator (the common factor exp(mx) dropped from g, h, s); with
    ``with_sum`` also sum r, so that s / sum r is the responsibility-weighted precision.
    """
    diff = means - y
    logr = c - 0.5 * diff * diff * inv_var
    mx = logr.max(axis=0)
    r = np.exp(logr - mx)
    ri = r * inv_var
    s = ri.sum(axis=0)
    rid = ri * diff
    g = rid.sum(axis=0)
    h = (rid * diff * inv_var).sum(axis=0) - s
    rsum = r.sum(axis=0)
    logp = mx + np.log(rsum)
    if with_sum:
        return logp, g, h, s, rsum
    return logp, g, h, s


#: Candidate masses closer than this to the largest count as a tie, broken by the density (see the
#: module docstring): one percentage point of error probability, below what any cutoff resolves.
MASS_TIE_TOL = 0.01

#: Components lighter than this (relative to the heaviest) start no mode search: whatever bump
#: they make holds a negligible mass and cannot be the prediction.
_MIN_START_WEIGHT = 1e-9


def _ascend(y: np.ndarray, row: np.ndarray, c_all: np.ndarray, means: np.ndarray, iv_all: np.ndarray,
            support: tuple[float, float], max_iter: int, xtol: float) -> np.ndarray:
    """Climb the pdf from points y (A,) of mixtures ``row`` (A,) to a local maximum (or an edge).

    Newton steps where the pdf is concave, stretched mean-shift steps elsewhere; a step that
    lowered the pdf is replaced by the plain mean-shift step from the same point (an ascent
    step: it maximizes the EM bound of the pdf), so the pdf never decreases along a search.
    """
    lo_s, hi_s = support
    out = y.copy()
    pos = np.arange(y.size)
    y = y.copy()
    # Component-major (M, A) working arrays, see _derivatives.
    c, mu, iv = c_all[row].T.copy(), means[row].T.copy(), iv_all[row].T.copy()
    prev_logp = np.full(y.size, -np.inf)
    prev_ms = y.copy()
    boost = np.ones(y.size)
    for _ in range(max_iter):
        if y.size == 0:
            break
        logp, g, h, s, rsum = _derivatives(y, c, mu, iv, with_sum=True)
        worse = logp < prev_logp - 1e-12 * np.abs(prev_logp)
        ms = np.clip(y + g / s, lo_s, hi_s)
        concave = h < 0
        # On a flat shoulder (convex pdf) mean-shift crawls: stretch its step by a factor that
        # doubles while the steps keep succeeding.
        boost = np.where(worse | concave, 1.0, np.minimum(boost * 2.0, 1e6))
        step = np.where(concave, -g / np.where(concave, h, -1.0), boost * (g / s))
        # Never stride further than the mean-shift step or half the local scale (the
        # responsibility-weighted std), whichever is longer: a longer stride could leap over a
        # small dip into another maximum's basin.
        cap = np.maximum(np.abs(g / s), 0.5 / np.sqrt(s / rsum))
        step = np.clip(step, -cap, cap)
        prop = np.where(worse, prev_ms, np.clip(y + step, lo_s, hi_s))
        done = (np.abs(prop - y) <= xtol * np.maximum(1.0, np.abs(y))) & ~worse
        prev_logp = np.where(worse, prev_logp, logp)
        prev_ms = np.where(worse, prev_ms, ms)
        y = prop
        out[pos] = y  # converged entries keep their last value
        n_done = int(np.count_nonzero(done))
        if n_done:
            if n_done == y.size:
                break
            # Compaction copies the working set; do it only when it pays off.
            if n_done * 8 >= y.size or y.size < 4096:
                keep = ~done
                y, c, mu, iv = y[keep], c[:, keep], mu[:, keep], iv[:, keep]
                prev_logp, prev_ms, pos, boost = prev_logp[keep], prev_ms[keep], pos[keep], boost[keep]
    return out


def find_modes(weights: np.ndarray, means: np.ndarray, stds: np.ndarray, support: tuple[float, float], *,
               log_z: np.ndarray | None = None, max_iter: int = 200,
               xtol: float = 1e-8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local maxima of the support-renormalized mixture pdf.

    Args:
        weights, means, stds: (N, M); rows of weights sum to 1 (zero weights allowed).
        support: (lo, hi) mm/h.
    Returns:
        candidates (N, 3M + 1) sorted per row; valid (N, 3M + 1) bool: a distinct local maximum
        (an edge counts when the pdf's slope points out of the support); log_density (N, 3M + 1):
        log pdf at each candidate up to a per-row constant (-inf where not valid). Every row has
        at least one valid candidate.
    """
    lo_s, hi_s = support
    N, M = weights.shape
    if log_z is None:
        log_z = support_log_mass(means, stds, support)
    with np.errstate(divide="ignore"):
        c_all = np.log(weights) - log_z - np.log(stds)  # -inf for dead components
    iv_all = 1.0 / (stds * stds)
    live_w = weights > _MIN_START_WEIGHT * np.max(weights, axis=1, keepdims=True)
    # Starts: every component mean, and the midpoint of every pair of neighbouring (sorted)
    # means whose components overlap. The midpoints catch a mode made by several overlapping
    # components whose own means all lie in the basins of narrower neighbours.
    order = np.argsort(np.where(live_w, means, np.inf), axis=1)
    mu_s = np.take_along_axis(means, order, axis=1)
    sd_s = np.take_along_axis(stds, order, axis=1)
    ok_s = np.take_along_axis(live_w, order, axis=1)
    mid = 0.5 * (mu_s[:, 1:] + mu_s[:, :-1])
    overlap = ok_s[:, 1:] & ok_s[:, :-1] & (mu_s[:, 1:] - mu_s[:, :-1] < 2.0 * (sd_s[:, 1:] + sd_s[:, :-1]))
    start = np.clip(np.concatenate([means, mid], axis=1), lo_s, hi_s)
    searched = np.concatenate([live_w, overlap], axis=1)
    S = start.shape[1]
    # Unsearched slots become duplicates of the lower edge, a candidate anyway (merged later).
    final = np.where(searched, start, lo_s)
    pos = np.flatnonzero(searched.reshape(-1))  # flat (row, slot) index of each search
    final.reshape(-1)[pos] = _ascend(start.reshape(-1)[pos], pos // S, c_all, means, iv_all, support, max_iter, xtol)
    # A component whose search was captured by another maximum (it ended over 0.1 std away
    # from the component's mean) may still make a bump of its own on the far side, e.g. a broad
    # expert with a narrow one on its flank: search once more from mean -+ std there.
    fin_m = final[:, :M]
    captured = live_w & (np.abs(fin_m - means) > 0.1 * stds) & (means > lo_s) & (means < hi_s)
    extra = np.clip(means - np.sign(fin_m - means) * stds, lo_s, hi_s)
    extra_final = np.where(captured, extra, lo_s)
    epos = np.flatnonzero(captured.reshape(-1))
    if epos.size:
        extra_final.reshape(-1)[epos] = _ascend(extra.reshape(-1)[epos], epos // M, c_all, means, iv_all, support,
                                                max_iter, xtol)
    final = np.concatenate([final, extra_final], axis=1)
    S = final.shape[1]
    cand = np.sort(np.concatenate([final, np.full((N, 1), lo_s), np.full((N, 1), hi_s)], axis=1), axis=1)
    C = S + 2
    # Merge duplicates first (most searches end on the same one or two maxima), then test only
    # the distinct candidates: sorted, so a duplicate sits right after its twin.
    tol = 1e-6 * np.maximum(1.0, np.abs(cand))
    distinct = np.ones((N, C), dtype=bool)
    distinct[:, 1:] = (cand[:, 1:] - cand[:, :-1]) > tol[:, 1:]
    r_idx, c_idx = np.nonzero(distinct)
    pts = cand[r_idx, c_idx]
    logp_d, g, h, s = _derivatives(pts, c_all[r_idx].T, means[r_idx].T, iv_all[r_idx].T)
    at_lo = pts <= lo_s
    at_hi = pts >= hi_s
    interior = ~at_lo & ~at_hi
    # Interior: a stationary point (mean-shift step below 1e-6 of the support) that is not a
    # minimum; edges: the slope points out of the support.
    ok = (interior & (h <= 0) & (np.abs(g) <= 1e-6 * (hi_s - lo_s) * s)) | (at_lo & (g <= 0)) | (at_hi & (g >= 0))
    valid = np.zeros((N, C), dtype=bool)
    valid[r_idx, c_idx] = ok
    # A search stopped by the iteration cap on a very flat top may fail the slope test; every
    # row keeps at least its highest point.
    logp = np.full((N, C), -np.inf)
    logp[r_idx, c_idx] = logp_d
    none = ~np.any(valid, axis=1)
    if np.any(none):
        valid[np.flatnonzero(none), np.argmax(logp[none], axis=1)] = True
    return cand, valid, np.where(valid, logp, -np.inf)


def _drop_shadowed_edges(cand: np.ndarray, valid: np.ndarray, logp: np.ndarray, support: tuple[float, float], *,
                         window_rel: float, window_floor: float) -> None:
    """Invalidate (in place) edge candidates whose window is also the window of a higher interior
    maximum (see the module docstring). Rows keep at least one candidate: the higher maximum."""
    lo_s, hi_s = support
    interior = valid & (cand > lo_s) & (cand < hi_s)
    if not np.any(interior):
        return
    w_lo, w_hi = window_bounds(cand, rel=window_rel, floor=window_floor, support=support)
    for at_edge, same_window in ((cand <= lo_s, w_lo <= lo_s), (cand >= hi_s, w_hi >= hi_s)):
        edge = valid & at_edge
        if not np.any(edge):
            continue
        shares = interior & same_window  # interior maxima whose window was shifted onto this edge
        best_shared = np.max(np.where(shares, logp, -np.inf), axis=1)
        edge_logp = np.max(np.where(edge, logp, -np.inf), axis=1)
        shadowed = edge & (best_shared > edge_logp)[:, None]
        valid[shadowed] = False
        logp[shadowed] = -np.inf


def summarize(weights: np.ndarray, means: np.ndarray, stds: np.ndarray, *, support: tuple[float, float],
              window_rel: float, window_floor: float) -> MixtureSummary:
    """Prediction, error probability, candidates and moments of N mixtures (see module docstring).

    Args:
        weights, means, stds: (N, M) expert weights (rows sum to 1), means and stds (mm/h).
    """
    weights = np.asarray(weights, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    stds = np.asarray(stds, dtype=np.float64)
    N, M = weights.shape
    log_z = support_log_mass(means, stds, support)
    cand, valid, logp = find_modes(weights, means, stds, support, log_z=log_z)
    _drop_shadowed_edges(cand, valid, logp, support, window_rel=window_rel, window_floor=window_floor)
    C = cand.shape[1]
    mass = np.zeros((N, C))
    r_idx, c_idx = np.nonzero(valid)
    centers = cand[r_idx, c_idx]
    lo, hi = window_bounds(centers, rel=window_rel, floor=window_floor, support=support)
    mass[r_idx, c_idx] = window_mass(lo, hi, weights[r_idx], means[r_idx], stds[r_idx], log_z[r_idx])
    # Largest mass; masses within MASS_TIE_TOL of it are a tie, won by the highest density.
    top = np.max(np.where(valid, mass, -1.0), axis=1, keepdims=True)
    tied = valid & (mass >= top - MASS_TIE_TOL)
    best = np.argmax(np.where(tied, logp, -np.inf), axis=1)
    rows = np.arange(N)
    prediction = cand[rows, best]
    best_mass = mass[rows, best]
    wlo, whi = window_bounds(prediction, rel=window_rel, floor=window_floor, support=support)
    mean, std = truncated_moments(weights, means, stds, log_z, support)
    return MixtureSummary(
        prediction=prediction, error_prob=np.clip(1.0 - best_mass, 0.0, 1.0), window_lo=wlo, window_hi=whi,
        candidates=cand, candidate_mass=mass, candidate_valid=valid, mean=mean, std=std,
    )
