"""Polynomial basis: term layout, standardization, folding of the column scaling."""

from __future__ import annotations

import itertools

import numpy as np

from rainfall_core.model.basis import PolynomialBasis, monomial_index, n_basis_terms


def test_nine_inputs_degree_two_give_55_terms_in_lexicographic_order():
    assert n_basis_terms(9, 2) == 55
    terms = monomial_index(3, 2)
    expected = [()] + [(i,) for i in range(3)] + list(itertools.combinations_with_replacement(range(3), 2))
    got = [tuple(int(v) for v in row if v >= 0) for row in terms]
    assert got == expected


def test_monomials_equal_products_of_standardized_inputs(rng):
    X = rng.normal(3.0, 2.0, size=(40, 4))
    for degree in (0, 1, 2, 3):
        b = PolynomialBasis.fit(X, degree=degree)
        Z = (X - b.x_mean) / b.x_std
        expected = np.array([[np.prod([z[i] for i in row if i >= 0]) for row in b.terms] for z in Z])
        assert np.allclose(b.raw(X), expected)


def test_columns_standardized_and_bias_kept_at_one(rng):
    X = rng.normal(size=(500, 5)) * [1, 10, 100, 0.1, 3] + [0, 5, -7, 1, 2]
    b = PolynomialBasis.fit(X, degree=2)
    Phi = b.transform(X)
    assert np.all(Phi[:, 0] == 1.0)
    assert np.allclose(Phi[:, 1:].mean(axis=0), 0.0, atol=1e-10)
    assert np.allclose(Phi[:, 1:].std(axis=0), 1.0, atol=1e-10)


def test_constant_feature_gives_no_nan(rng):
    X = np.column_stack([rng.normal(size=30), np.full(30, 4.2)])
    b = PolynomialBasis.fit(X, degree=2)
    Phi = b.transform(np.vstack([X, [[0.0, 100.0]]]))
    assert np.all(np.isfinite(Phi))
    single = PolynomialBasis.fit(X[:1], degree=2)
    assert np.all(np.isfinite(single.transform(X)))


def test_weights_equal_duplicated_rows(rng):
    X = rng.normal(size=(20, 3))
    counts = rng.integers(1, 4, size=20)
    a = PolynomialBasis.fit(X, degree=2, weights=counts.astype(float))
    b = PolynomialBasis.fit(np.repeat(X, counts, axis=0), degree=2)
    for f in ("x_mean", "x_std", "phi_mean", "phi_std"):
        assert np.allclose(getattr(a, f), getattr(b, f))


def test_fold_moves_the_column_scaling_into_the_weights(rng):
    X = rng.normal(size=(50, 4)) * 5 + 2
    b = PolynomialBasis.fit(X, degree=2)
    W = rng.normal(size=(b.n_terms, 3))
    Xn = rng.normal(size=(10, 4)) * 5
    assert np.allclose(b.transform(Xn) @ W, b.raw(Xn) @ b.fold(W), rtol=1e-10, atol=1e-10)


def test_change_matrix_reexpresses_another_scaling(rng):
    X = rng.normal(size=(300, 4)) * [1, 10, 0.1, 3] + [0, 50, -1, 2]
    for degree in (1, 2, 3):
        ref = PolynomialBasis.fit(X, degree=degree)
        node = PolynomialBasis.fit(X[X[:, 1] > 55], degree=degree)  # a node's own, narrower scaling
        Xn = rng.normal(size=(20, 4)) * [1, 10, 0.1, 3] + [0, 50, -1, 2]
        assert np.allclose(ref.raw(Xn) @ node.change_matrix(ref), node.raw(Xn), rtol=1e-9, atol=1e-9)
