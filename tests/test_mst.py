"""The EMST equals a brute-force MST, including degenerate clouds, on both of its kernels
(dense Prim for small clouds, kd-tree Boruvka for large ones)."""

from __future__ import annotations

import numpy as np
import pytest
from mst_oracle import prim_dense_mst_length

from rainfall_core.features import mst
from rainfall_core.features.mst import DENSE_MAX, emst_edges, emst_length


@pytest.fixture(params=["prim", "boruvka"])
def kernel(request, monkeypatch):
    """Run the test once with every cloud on dense Prim and once with every cloud on Boruvka."""
    monkeypatch.setattr(mst, "DENSE_MAX", 10**9 if request.param == "prim" else 1)
    return request.param


def assert_is_spanning_tree(points: np.ndarray, edges: np.ndarray, lengths: np.ndarray) -> None:
    n = len(points)
    assert edges.shape == (max(n - 1, 0), 2) and lengths.shape == (max(n - 1, 0),)
    if n < 2:
        return
    np.testing.assert_allclose(lengths, np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1),
                               rtol=1e-12, atol=1e-12)
    parent = list(range(n))  # union-find: n-1 edges without a cycle span the cloud

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        ra, rb = find(int(a)), find(int(b))
        assert ra != rb, "cycle in the tree"
        parent[ra] = rb


def check(points: np.ndarray) -> None:
    edges, lengths = emst_edges(points)
    assert_is_spanning_tree(np.asarray(points, float), edges, lengths)
    want = prim_dense_mst_length(np.asarray(points, float))
    assert lengths.sum() == pytest.approx(want, rel=1e-10, abs=1e-12)


@pytest.mark.parametrize("n", [2, 3, 4, 10, DENSE_MAX, DENSE_MAX + 1, 120, 700, 2500])
def test_uniform_clouds(rng, n):
    check(rng.uniform([-5, -5, -1], [5, 5, 4], (n, 3)))


def test_many_small_random_clouds(rng, kernel):
    for _ in range(60):
        n = int(rng.integers(2, 200))
        check(rng.normal(0, rng.uniform(0.1, 3), (n, 3)))


def test_duplicate_points(rng, kernel):
    base = rng.uniform(0, 4, (250, 3))
    pts = np.concatenate([base, base[rng.integers(0, 250, 300)], base[:5]])
    rng.shuffle(pts)
    check(pts)
    assert emst_length(np.repeat(base, 4, axis=0)) == pytest.approx(prim_dense_mst_length(base), rel=1e-10)


def test_all_points_identical(kernel):
    edges, lengths = emst_edges(np.ones((50, 3)))
    assert len(edges) == 49 and np.all(lengths == 0)


def test_collinear_points(rng, kernel):
    check(np.outer(rng.uniform(0, 10, 400), [1.0, -2.0, 0.5]) + 3.0)
    check(np.outer(np.arange(60.0), [0, 0, 1]))


def test_coplanar_points(rng, kernel):
    check(np.c_[rng.uniform(0, 5, (600, 2)), np.full(600, 1.5)])


def test_lattices_with_equal_edge_lengths(kernel):
    cube = np.stack(np.meshgrid(*[np.arange(7.0)] * 3), -1).reshape(-1, 3)
    check(cube)
    assert emst_length(cube) == pytest.approx(len(cube) - 1)
    square = np.c_[np.stack(np.meshgrid(np.arange(25.0), np.arange(25.0)), -1).reshape(-1, 2), np.zeros(625)]
    check(square)


def test_clustered_and_separated_clouds(rng, kernel):
    centres = rng.uniform(-5, 5, (8, 3))
    check(np.concatenate([rng.normal(c, 0.05, (150, 3)) for c in centres]))
    check(np.concatenate([rng.uniform(0, 1, (400, 3)), rng.uniform(100, 101, (300, 3))]))
    check(np.concatenate([rng.normal(0, 0.01, (900, 3)), rng.uniform(-5, 5, (200, 3))]))


def test_two_and_three_points_by_hand(kernel):
    assert emst_length(np.array([[0, 0, 0], [3, 4, 0]])) == pytest.approx(5.0)
    assert emst_length(np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0]])) == pytest.approx(3.0)
    assert emst_length(np.zeros((1, 3))) == 0.0 and emst_length(np.zeros((0, 3))) == 0.0


def test_float32_input_is_accepted(rng, kernel):
    pts = rng.uniform(0, 5, (300, 3)).astype(np.float32)
    assert emst_length(pts) == pytest.approx(prim_dense_mst_length(pts.astype(np.float64)), rel=1e-10)


def test_large_lattice_and_duplicates_beyond_the_dense_size(rng):
    """Clouds above DENSE_MAX (the default dispatch) with massive ties and repeated points."""
    cube = np.stack(np.meshgrid(*[np.arange(16.0)] * 3), -1).reshape(-1, 3)
    assert len(cube) > DENSE_MAX
    check(cube)
    base = rng.normal(0, 1.0, (2000, 3))
    dup = np.concatenate([base, base[rng.integers(0, 2000, DENSE_MAX - 1500)]])
    assert len(dup) > DENSE_MAX
    check(dup)


def test_dense_prim_at_its_largest_size_on_a_ring_with_ties(rng):
    """Dense Prim at DENSE_MAX points (the default dispatch): a rain-like ring 4-8 m out with
    duplicated points and a lattice patch (many equal keys, zero keys) mixed in."""
    n_ring = DENSE_MAX - 600
    r, az = rng.uniform(4, 8, n_ring), rng.uniform(0, 2 * np.pi, n_ring)
    ring = np.c_[r * np.cos(az), r * np.sin(az), rng.uniform(-1, 2, n_ring)]
    patch = np.stack(np.meshgrid(*[np.arange(0.0, 0.8, 0.1)] * 3), -1).reshape(-1, 3) + [5.0, 0, 0]
    pts = np.concatenate([ring, patch, ring[: 600 - len(patch)]])
    assert len(pts) == DENSE_MAX
    check(pts)


def test_two_dimensional_input_and_bad_shapes(kernel, rng):
    flat = rng.uniform(0, 5, (300, 2))
    assert emst_length(flat) == pytest.approx(prim_dense_mst_length(flat), rel=1e-10)
    with pytest.raises(ValueError, match="D <= 3"):
        emst_edges(np.zeros((10, 4)))
    with pytest.raises(ValueError, match="finite"):
        emst_edges(np.array([[0.0, 0, 0], [1, np.nan, 0], [2, 0, 0]]))
