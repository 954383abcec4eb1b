"""Variational Bayesian logistic regression (Jaakkola-Jordan bound; Bishop 2006, section 10.6).

Model: p(t=1 | w) = sigmoid(w^T phi), w ~ N(0, I/alpha), alpha ~ Gamma(a0, b0). The sigmoid is
bounded below by a Gaussian in w with one local parameter xi_n per sample, which makes
q(w) = N(m, S) and q(alpha) = Gamma(aN, bN) conjugate. Coordinate ascent over q(w), q(alpha) and
the xi's (all updated at once, vectorized: the published code looped over them in Python).
Samples carry integer weights, so "duplicating samples to balance the classes" costs nothing.

Predictive: sigmoid(kappa(s2) m^T phi), kappa(s2) = (1 + pi s2 / 8)^(-1/2), s2 = phi^T S phi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dtrtri
from scipy.special import expit

from rainfall_core.model import _gamma

_LOG_2PI = math.log(2.0 * math.pi)
# Cap of the over-relaxation factor of the local parameters (see VBLogisticRegression.fit).
_MAX_OMEGA = 8.0


def jj_lambda(xi: np.ndarray) -> np.ndarray:
    """lambda(xi) = tanh(xi/2) / (4 xi), with its limit 1/8 at xi = 0."""
    xi = np.abs(xi)
    small = xi < 1e-6
    safe = np.where(small, 1.0, xi)
    return np.where(small, 0.125 - xi * xi / 96.0, np.tanh(0.5 * safe) / (4.0 * safe))


def _cholesky(a: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor; adds a tiny jitter if rounding made ``a`` indefinite."""
    try:
        return np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        jitter = 1e-10 * float(np.trace(a)) / a.shape[0]
        return np.linalg.cholesky(a + jitter * np.eye(a.shape[0]))


def log_sigmoid(x: np.ndarray) -> np.ndarray:
    """ln sigmoid(x) without overflow."""
    return -np.logaddexp(0.0, -x)


@dataclass
class VBLogisticRegression:
    """A fitted variational logistic regression.

    Attributes:
        mean: (P,) posterior mean m.   cov: (P, P) covariance S.   cov_factor: R, S = R R^T.
        a_n, b_n: q(alpha) shape and rate.
        n_iter, converged, bounds: as for :class:`VBLinearRegression`.
    """

    mean: np.ndarray
    cov: np.ndarray
    cov_factor: np.ndarray
    a_n: float
    b_n: float
    n_iter: int = 0
    converged: bool = False
    bounds: list[float] = field(default_factory=list)

    @property
    def bound(self) -> float:
        return self.bounds[-1] if self.bounds else float("nan")

    @classmethod
    def fit(cls, Phi: np.ndarray, t: np.ndarray, *, weights: np.ndarray | None = None,
            prior: tuple[float, float] = (1.0, 1.0), tol: float = 1e-6, max_iter: int = 1000,
            xi_init: float = 1.0) -> VBLogisticRegression:
        """Fit on a basis matrix.

        Args:
            Phi: (N, P) basis matrix.
            t: (N,) labels in {0, 1}.
            weights: (N,) sample multiplicities (default 1).
            prior: (a0, b0) Gamma shape/rate of alpha.
            tol: stop when the lower bound changes by less than this (absolute, nats).
            max_iter: iteration cap.
            xi_init: initial value of every xi.
        """
        a0, b0 = (float(v) for v in prior)
        Phi = np.asarray(Phi, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        N, P = Phi.shape
        w = np.ones(N) if weights is None else np.asarray(weights, dtype=np.float64)
        r = Phi.T @ (w * (t - 0.5))
        a_n = a0 + 0.5 * P

        def cycle(xi: np.ndarray, e_a: float):
            """One coordinate-ascent sweep from (xi, E[alpha]): q(w), then q(alpha), then xi.
            Returns the new (xi, E[alpha]), the lower bound there, and q(w)."""
            # q(w) given xi and E[alpha]: precision = L L^T (Cholesky), S = L^-T L^-1.
            B = Phi * np.sqrt(2.0 * w * jj_lambda(xi))[:, None]
            prec = B.T @ B
            prec[np.diag_indices(P)] += e_a
            L = _cholesky(prec)
            L_inv, info = dtrtri(L, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError("singular precision matrix")
            factor = L_inv.T  # S = factor @ factor.T
            m = factor @ (L_inv @ r)
            tr_s = float(np.sum(L_inv * L_inv))
            mm = float(m @ m)
            log_det_s = -2.0 * float(np.sum(np.log(np.diag(L))))
            # q(alpha) given q(w)
            b_n = b0 + 0.5 * (mm + tr_s)
            e_a_new = a_n / b_n
            eln_a = _gamma.expected_log(a_n, b_n)
            # xi given q(w): xi^2 = phi^T (S + m m^T) phi, all samples at once
            proj = Phi @ factor
            act = Phi @ m
            xi_new = np.sqrt(np.einsum("ij,ij->i", proj, proj) + act * act)
            # After the xi update the quadratic term of the JJ bound vanishes.
            data_term = float(np.sum(w * (log_sigmoid(xi_new) + (t - 0.5) * act - 0.5 * xi_new)))
            bound = (
                data_term
                + 0.5 * P * (eln_a - _LOG_2PI) - 0.5 * e_a_new * (mm + tr_s)
                + _gamma.expected_log_prior(a0, b0, e_a_new, eln_a)
                + 0.5 * log_det_s + 0.5 * P * (1.0 + _LOG_2PI)
                + _gamma.entropy(a_n, b_n)
            )
            return xi_new, e_a_new, bound, m, factor, b_n

        # Plain coordinate ascent converges linearly and, on nearly separable classes, slowly.
        # Over-relaxation: the next sweep starts from x + omega * (F(x) - x) for the local
        # parameters x = (xi, E[alpha]), omega doubling while the bound keeps rising; a sweep that
        # lowers the bound is discarded and redone from the plain update (omega back to 1), so
        # the recorded bounds never decrease and every accepted state is a valid q.
        x_xi, x_ea = np.full(N, float(xi_init)), a0 / b0
        omega = 1.0
        bounds: list[float] = []
        converged = False
        plain: tuple[np.ndarray, float] | None = None
        it = 0
        state = None
        for it in range(1, max_iter + 1):
            f_xi, f_ea, bound, m, factor, b_n = cycle(x_xi, x_ea)
            if bounds and bound < bounds[-1] and plain is not None:
                x_xi, x_ea = plain  # reject the extrapolated start
                omega = 1.0
                plain = None
                continue
            state = (m, factor, b_n)
            bounds.append(bound)
            if len(bounds) > 1 and abs(bounds[-1] - bounds[-2]) < tol:
                converged = True
                break
            plain = (f_xi, f_ea)
            omega = min(2.0 * omega, _MAX_OMEGA) if len(bounds) > 1 else 1.0
            x_xi = np.abs(x_xi + omega * (f_xi - x_xi))
            x_ea = max(x_ea + omega * (f_ea - x_ea), 1e-3 * f_ea)
            if omega == 1.0:
                plain = None
        m, factor, b_n = state  # type: ignore[misc]
        cov = factor @ factor.T
        return cls(mean=m, cov=cov, cov_factor=factor, a_n=a_n, b_n=b_n, n_iter=it, converged=converged,
                   bounds=bounds)

    def predict_proba(self, Phi: np.ndarray) -> np.ndarray:
        """p(t = 1 | phi) for (N, P) basis rows -> (N,)."""
        act = Phi @ self.mean
        proj = Phi @ self.cov_factor
        s2 = np.einsum("ij,ij->i", proj, proj)
        return expit(act / np.sqrt(1.0 + math.pi * s2 / 8.0))
