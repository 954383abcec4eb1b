"""Variational Bayesian linear regression (Bishop 10.3 with a Gamma noise prior)."""

from __future__ import annotations

import numpy as np

from rainfall_core.model.basis import PolynomialBasis
from rainfall_core.model.vb_linear import VBLinearRegression


def _poly_data(rng, n=600, noise=0.3):
    x = rng.uniform(-2, 2, size=(n, 1))
    f = lambda v: 2.0 + 3.0 * v[:, 0] - 0.5 * v[:, 0] ** 2  # noqa: E731
    return x, f(x) + rng.normal(0, noise, n), f


def test_recovers_a_known_polynomial_and_the_noise_level(rng):
    x, t, f = _poly_data(rng)
    basis = PolynomialBasis.fit(x, degree=2)
    model = VBLinearRegression.fit(basis.transform(x), t)
    grid = np.linspace(-1.9, 1.9, 50)[:, None]
    mu, var = model.predict(basis.transform(grid))
    assert np.max(np.abs(mu - f(grid))) < 0.08
    noise_std = 1.0 / np.sqrt(model.noise_precision)
    assert abs(noise_std - 0.3) < 0.03
    assert model.converged and model.n_iter < 1000
    # predictive variance = noise + parameter uncertainty, larger far from the data
    far_mu, far_var = model.predict(basis.transform(np.array([[6.0]])))
    assert np.all(var > 1.0 / model.noise_precision)
    assert far_var[0] > 2 * var.max()


def test_lower_bound_never_decreases(rng):
    for seed in range(4):
        r = np.random.default_rng(seed)
        X = r.normal(size=(200, 3))
        t = X @ r.normal(size=3) + r.normal(0, 0.5, 200) + 10.0
        basis = PolynomialBasis.fit(X, degree=2)
        model = VBLinearRegression.fit(basis.transform(X), t, tol=1e-12, max_iter=300)
        b = np.asarray(model.bounds)
        assert len(b) > 3
        assert np.all(np.diff(b) >= -1e-9 * np.abs(b[1:])), np.diff(b).min()


def test_bound_stays_finite_for_many_samples(rng):
    # gamma() itself overflows at shape N/2 > 171; the bound is computed with gammaln.
    x, t, _ = _poly_data(rng, n=5000)
    model = VBLinearRegression.fit(PolynomialBasis.fit(x, degree=2).transform(x), t)
    assert np.isfinite(model.bound) and model.converged


def test_max_iter_caps_the_iterations(rng):
    x, t, _ = _poly_data(rng, n=50)
    model = VBLinearRegression.fit(PolynomialBasis.fit(x, degree=2).transform(x), t, tol=1e-300, max_iter=3)
    assert model.n_iter == 3 and not model.converged and len(model.bounds) == 3


def test_prior_hyperparameters_are_used(rng):
    x, t, _ = _poly_data(rng, n=5)
    Phi = PolynomialBasis.fit(x, degree=2).transform(x)
    weak = VBLinearRegression.fit(Phi, t)
    strong = VBLinearRegression.fit(Phi, t, prior=(1e4, 1e-2, 1.0, 1.0))  # E[alpha] prior 1e6: weights ~0
    assert np.linalg.norm(strong.mean) < 0.05 * np.linalg.norm(weak.mean)
