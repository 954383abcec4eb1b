"""Polynomial basis fitted per tree node.

The node's inputs are standardized with the node's own training mean and std, every monomial up
to ``degree`` is formed (the bias included: 9 inputs at degree 2 give 1 + 9 + 45 = 55 terms), and
the basis columns are standardized again with the bias column kept at exactly 1. Constant columns
(zero std) are left unscaled so that a node trained on a single distinct input never divides by 0.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


def monomial_index(n_inputs: int, degree: int) -> np.ndarray:
    """Input indices of every monomial up to ``degree``, padded with -1.

    Returns:
        (P, degree) int array; row 0 is the bias (all -1), then degree 1, 2, ... monomials in
        ``itertools.combinations_with_replacement`` order. Entry -1 means "factor 1".
    """
    rows: list[tuple[int, ...]] = [()]
    for d in range(1, degree + 1):
        rows.extend(itertools.combinations_with_replacement(range(n_inputs), d))
    out = np.full((len(rows), max(degree, 1)), -1, dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def n_basis_terms(n_inputs: int, degree: int) -> int:
    """Number of monomials up to ``degree`` in ``n_inputs`` variables (bias included)."""
    return int(monomial_index(n_inputs, degree).shape[0])


_Z_MAX = 1e6


@dataclass(frozen=True)
class PolynomialBasis:
    """A fitted polynomial basis.

    Attributes:
        degree: highest monomial degree (0 = bias only).
        x_mean, x_std: (F,) input scaling.
        terms: (P, max(degree, 1)) monomial index table (see :func:`monomial_index`).
        phi_mean, phi_std: (P,) basis column scaling; entry 0 (bias) is 0 and 1.
    """

    degree: int
    x_mean: np.ndarray
    x_std: np.ndarray
    terms: np.ndarray
    phi_mean: np.ndarray
    phi_std: np.ndarray

    @property
    def n_terms(self) -> int:
        return int(self.terms.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.x_mean.shape[0])

    @classmethod
    def fit(cls, X: np.ndarray, *, degree: int = 2, weights: np.ndarray | None = None) -> PolynomialBasis:
        """Fit the scalings on a node's training inputs.

        Args:
            X: (N, F) inputs, N >= 1.
            degree: highest monomial degree.
            weights: optional (N,) non-negative sample multiplicities (duplicated samples).
        """
        X = np.asarray(X, dtype=np.float64)
        x_mean = np.average(X, axis=0, weights=weights)
        x_std = np.sqrt(np.average((X - x_mean) ** 2, axis=0, weights=weights))
        x_std = np.where(x_std > 1e-12 * np.maximum(1.0, np.abs(x_mean)), x_std, 1.0)
        terms = monomial_index(X.shape[1], degree)
        P = terms.shape[0]
        raw = _monomials((X - x_mean) / x_std, terms)
        phi_mean = np.average(raw, axis=0, weights=weights)
        phi_std = np.sqrt(np.average((raw - phi_mean) ** 2, axis=0, weights=weights))
        phi_std = np.where(phi_std > 1e-12, phi_std, 1.0)
        phi_mean[0], phi_std[0] = 0.0, 1.0  # bias column stays exactly 1
        assert phi_mean.shape == (P,)
        return cls(degree=degree, x_mean=x_mean, x_std=x_std, terms=terms, phi_mean=phi_mean, phi_std=phi_std)

    def transform(self, X: np.ndarray) -> np.ndarray:
        """(N, F) inputs -> (N, P) standardized basis matrix (column 0 is 1)."""
        X = np.asarray(X, dtype=np.float64)
        raw = self.raw(X)
        raw -= self.phi_mean
        raw /= self.phi_std
        return raw

    def raw(self, X: np.ndarray) -> np.ndarray:
        """(N, F) inputs -> (N, P) monomials of the standardized inputs, before column scaling."""
        X = np.asarray(X, dtype=np.float64)
        # A sample a million standard deviations out is meaningless anyway; clipping keeps its
        # monomials finite (no inf/NaN downstream) for any finite input.
        Z = np.clip((X - self.x_mean) / self.x_std, -_Z_MAX, _Z_MAX)
        return _monomials(Z, self.terms)

    def change_matrix(self, ref: PolynomialBasis) -> np.ndarray:
        """(P, P) matrix A with ``self.raw(X) == ref.raw(X) @ A`` (same degree and inputs).

        Each standardized input of this basis is an affine function of ref's, z = a z_ref + b, so
        each monomial of this basis is a polynomial of ref's monomials of at most the same
        degree. This lets inference build the monomials once and serve every node from them.
        (Exact up to rounding, apart from ``raw``'s clipping of extreme inputs.)
        """
        if ref.degree != self.degree or ref.n_inputs != self.n_inputs:
            raise ValueError("change_matrix needs bases of the same degree and number of inputs")
        a = ref.x_std / self.x_std
        b = (ref.x_mean - self.x_mean) / self.x_std
        index = {tuple(int(v) for v in row if v >= 0): j for j, row in enumerate(ref.terms)}
        A = np.zeros((self.n_terms, self.n_terms))
        for col, row in enumerate(self.terms):
            factors = [int(v) for v in row if v >= 0]
            # expand prod_i (a_i z_i + b_i): each factor contributes either a_i z_i or b_i
            poly: dict[tuple[int, ...], float] = {(): 1.0}
            for i in factors:
                nxt: dict[tuple[int, ...], float] = {}
                for mono, coef in poly.items():
                    with_z = tuple(sorted(mono + (i,)))
                    nxt[with_z] = nxt.get(with_z, 0.0) + coef * a[i]
                    nxt[mono] = nxt.get(mono, 0.0) + coef * b[i]
                poly = nxt
            for mono, coef in poly.items():
                A[index[mono], col] += coef
        return A

    def fold(self, W: np.ndarray) -> np.ndarray:
        """Fold the column scaling into weights: ``transform(X) @ W == raw(X) @ fold(W)``.

        Inference uses this to skip standardizing the (N, P) basis matrix. W: (P, k) -> (P, k).
        """
        W = np.asarray(W, dtype=np.float64)
        out = W / self.phi_std[:, None]
        out[0] -= (self.phi_mean / self.phi_std) @ W
        return out


def _monomials(Z: np.ndarray, terms: np.ndarray) -> np.ndarray:
    """Evaluate the monomials of ``terms`` on standardized inputs Z (N, F) -> (N, P).

    Uses the lexicographic layout of ``terms``: the degree-k monomials whose first factor is
    input i are Z_i times the contiguous run of degree-(k-1) monomials whose first factor is
    >= i, so each block is one slice product (no gathers).
    """
    N, F = Z.shape
    P = terms.shape[0]
    degree = int(np.max(np.sum(terms >= 0, axis=1))) if P > 1 else 0
    out = np.empty((N, P))
    out[:, 0] = 1.0
    if degree == 0:
        return out
    out[:, 1 : 1 + F] = Z
    # starts[j] = column of the first degree-(k-1) monomial whose first factor is j; end = end of run.
    prev_starts = list(range(1, 1 + F))
    prev_end = 1 + F
    col = prev_end
    for _ in range(2, degree + 1):
        starts = []
        for i in range(F):
            src = prev_starts[i]
            width = prev_end - src
            starts.append(col)
            np.multiply(Z[:, i : i + 1], out[:, src:prev_end], out=out[:, col : col + width])
            col += width
        prev_starts, prev_end = starts, col
    assert col == P, "monomial layout mismatch"
    return out
