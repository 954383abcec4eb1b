"""Variational Bayesian linear regression (Bishop 2006, section 10.3, with a Gamma noise prior).

Model: t_n ~ N(w^T phi_n, 1/beta), w ~ N(0, I/alpha), alpha ~ Gamma(a0, b0), beta ~ Gamma(c0, d0).
Mean-field posterior q(w) q(alpha) q(beta) with q(w) = N(m, S), q(alpha) = Gamma(aN, bN),
q(beta) = Gamma(cN, dN), found by coordinate ascent on the lower bound (each update maximizes the
bound in its factor, so the bound never decreases).

Why an eigendecomposition: with A = Phi^T Phi = V diag(l) V^T fixed, every update depends on
alpha and beta only through d_i = E[alpha] + E[beta] l_i, so one iteration costs O(P) instead of a
P x P inverse. Predictive: N(m^T phi, 1/E[beta] + phi^T S phi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rainfall_core.model import _gamma

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class VBLinearRegression:
    """A fitted variational linear regression.

    Attributes:
        mean: (P,) posterior mean m of the weights.
        cov: (P, P) posterior covariance S.
        cov_factor: (P, P) R with S = R R^T (used for phi^T S phi).
        a_n, b_n: q(alpha) shape and rate.  c_n, d_n: q(beta) shape and rate.
        n_iter: iterations run; converged: bound change fell below tol.
        bounds: lower bound after each iteration (nats).
    """

    mean: np.ndarray
    cov: np.ndarray
    cov_factor: np.ndarray
    a_n: float
    b_n: float
    c_n: float
    d_n: float
    n_iter: int = 0
    converged: bool = False
    bounds: list[float] = field(default_factory=list)

    @property
    def noise_precision(self) -> float:
        """E[beta] (1 / (mm/h)^2 for rain-rate targets)."""
        return self.c_n / self.d_n

    @property
    def weight_precision(self) -> float:
        """E[alpha]."""
        return self.a_n / self.b_n

    @property
    def bound(self) -> float:
        return self.bounds[-1] if self.bounds else float("nan")

    @classmethod
    def fit(cls, Phi: np.ndarray, t: np.ndarray, *, prior: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
            tol: float = 1e-6, max_iter: int = 1000) -> VBLinearRegression:
        """Fit on a basis matrix.

        Args:
            Phi: (N, P) basis matrix, N >= 1.
            t: (N,) targets.
            prior: (a0, b0, c0, d0), Gamma shape/rate of alpha and of beta.
            tol: stop when the lower bound changes by less than this (absolute, nats).
            max_iter: iteration cap.
        """
        a0, b0, c0, d0 = (float(v) for v in prior)
        Phi = np.asarray(Phi, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        N, P = Phi.shape
        A = Phi.T @ Phi
        l, V = np.linalg.eigh(A)
        l = np.clip(l, 0.0, None)
        q = V.T @ (Phi.T @ t)
        q2 = q * q
        tt = float(t @ t)
        a_n = a0 + 0.5 * P
        c_n = c0 + 0.5 * N
        e_a, e_b = a0 / b0, c0 / d0
        b_n, d_n = b0, d0
        bounds: list[float] = []
        converged = False
        it = 0
        for it in range(1, max_iter + 1):
            # q(w) given E[alpha], E[beta]
            d = e_a + e_b * l
            mm = e_b * e_b * float(np.sum(q2 / (d * d)))          # m^T m
            tr_s = float(np.sum(1.0 / d))
            tr_as = float(np.sum(l / d))
            resid = max(tt - 2.0 * e_b * float(np.sum(q2 / d)) + e_b * e_b * float(np.sum(l * q2 / (d * d))), 0.0)
            log_det_s = -float(np.sum(np.log(d)))
            # q(alpha), q(beta) given q(w)
            b_n = b0 + 0.5 * (mm + tr_s)
            d_n = d0 + 0.5 * (resid + tr_as)
            e_a, e_b = a_n / b_n, c_n / d_n
            eln_a = _gamma.expected_log(a_n, b_n)
            eln_b = _gamma.expected_log(c_n, d_n)
            bound = (
                0.5 * N * (eln_b - _LOG_2PI) - 0.5 * e_b * (resid + tr_as)
                + 0.5 * P * (eln_a - _LOG_2PI) - 0.5 * e_a * (mm + tr_s)
                + _gamma.expected_log_prior(a0, b0, e_a, eln_a)
                + _gamma.expected_log_prior(c0, d0, e_b, eln_b)
                + 0.5 * log_det_s + 0.5 * P * (1.0 + _LOG_2PI)
                + _gamma.entropy(a_n, b_n) + _gamma.entropy(c_n, d_n)
            )
            bounds.append(bound)
            if len(bounds) > 1 and abs(bounds[-1] - bounds[-2]) < tol:
                converged = True
                break
        # The q(w) that goes with the final q(alpha), q(beta) (one more w-update never lowers the bound).
        d = e_a + e_b * l
        mean = V @ (e_b * q / d)
        factor = V / np.sqrt(d)
        cov = factor @ factor.T
        return cls(mean=mean, cov=cov, cov_factor=factor, a_n=a_n, b_n=b_n, c_n=c_n, d_n=d_n,
                   n_iter=it, converged=converged, bounds=bounds)

    def predict(self, Phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance for (N, P) basis rows -> ((N,), (N,))."""
        mu = Phi @ self.mean
        proj = Phi @ self.cov_factor
        var = 1.0 / self.noise_precision + np.einsum("ij,ij->i", proj, proj)
        return mu, var
