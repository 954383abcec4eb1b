"""Variational Bayesian logistic regression (Jaakkola-Jordan bound, Bishop 10.6)."""

from __future__ import annotations

import numpy as np
from scipy.special import expit

from rainfall_core.model.basis import PolynomialBasis
from rainfall_core.model.vb_logistic import VBLogisticRegression, jj_lambda


def test_separates_two_classes(rng):
    n = 400
    X = np.vstack([rng.normal([-2, 0], 1.0, (n, 2)), rng.normal([2, 1], 1.0, (n, 2))])
    t = np.r_[np.zeros(n), np.ones(n)]
    basis = PolynomialBasis.fit(X, degree=1)
    model = VBLogisticRegression.fit(basis.transform(X), t)
    Xt = np.vstack([rng.normal([-2, 0], 1.0, (n, 2)), rng.normal([2, 1], 1.0, (n, 2))])
    p = model.predict_proba(basis.transform(Xt))
    assert np.mean((p >= 0.5) == (t == 1)) > 0.95
    assert model.converged


def test_probabilities_are_calibrated_on_held_out_data(rng):
    def draw(n):
        x = rng.normal(0, 2, size=(n, 1))
        p_true = expit(1.5 * x[:, 0] - 0.5)
        return x, (rng.random(n) < p_true).astype(float), p_true

    x, t, _ = draw(4000)
    basis = PolynomialBasis.fit(x, degree=1)
    model = VBLogisticRegression.fit(basis.transform(x), t)
    xv, tv, pv_true = draw(20000)
    p = model.predict_proba(basis.transform(xv))
    assert np.mean(np.abs(p - pv_true)) < 0.02
    bins = np.clip((p * 10).astype(int), 0, 9)
    for b in range(10):
        sel = bins == b
        if sel.sum() > 500:
            assert abs(p[sel].mean() - tv[sel].mean()) < 0.04, (b, p[sel].mean(), tv[sel].mean())


def test_lower_bound_never_decreases(rng):
    for seed in range(4):
        r = np.random.default_rng(seed)
        X = r.normal(size=(300, 3))
        t = (X @ r.normal(size=3) + r.normal(0, 1, 300) > 0).astype(float)
        basis = PolynomialBasis.fit(X, degree=2)
        w = r.integers(1, 3, size=300).astype(float)
        model = VBLogisticRegression.fit(basis.transform(X), t, weights=w, tol=1e-12, max_iter=200)
        b = np.asarray(model.bounds)
        assert np.all(np.diff(b) >= -1e-9 * np.abs(b[1:])), np.diff(b).min()


def test_weights_equal_duplicated_samples(rng):
    X = rng.normal(size=(60, 2))
    t = (X[:, 0] + rng.normal(0, 1, 60) > 0).astype(float)
    counts = rng.integers(1, 4, size=60)
    Phi = PolynomialBasis.fit(X, degree=1).transform(X)
    a = VBLogisticRegression.fit(Phi, t, weights=counts.astype(float), tol=1e-10)
    b = VBLogisticRegression.fit(np.repeat(Phi, counts, axis=0), np.repeat(t, counts), tol=1e-10)
    assert np.allclose(a.mean, b.mean, atol=1e-6)
    assert np.allclose(a.cov, b.cov, atol=1e-6)


def test_predictive_is_moderated_by_parameter_uncertainty(rng):
    X = rng.normal(size=(30, 1))
    t = (X[:, 0] > 0).astype(float)
    basis = PolynomialBasis.fit(X, degree=1)
    model = VBLogisticRegression.fit(basis.transform(X), t)
    phi = basis.transform(np.array([[5.0]]))
    act = float((phi @ model.mean)[0])
    assert 0.5 < model.predict_proba(phi)[0] < expit(act)  # kappa < 1 pulls towards 0.5


def test_lambda_is_finite_at_zero():
    lam = jj_lambda(np.array([0.0, 1e-9, 1.0, 50.0]))
    assert np.allclose(lam[:2], 0.125)
    assert np.isclose(lam[2], np.tanh(0.5) / 4.0)
    assert np.all(np.isfinite(lam))
