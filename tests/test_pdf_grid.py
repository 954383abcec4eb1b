"""The mixture panel's grid and the band quantiles agree with the model's own numbers: a narrow
expert's peak is drawn where it is (an even 1 mm/h grid misses it), quantiles are exact."""

from __future__ import annotations

import numpy as np
import pytest

from rainfall_core.model.mixture import component_pdfs
from rainfall_core.model.pdf_grid import adaptive_grid, mixture_cdf, mixture_quantiles

SUPPORT = (0.0, 400.0)
# A narrow expert at 4.5 mm/h (sd 0.05) beside a broad one at 8 mm/h: the prediction's mode.
W, MU, SD = np.array([0.6, 0.4]), np.array([4.5, 8.0]), np.array([0.05, 3.0])


def _pdf(grid: np.ndarray) -> np.ndarray:
    return component_pdfs(grid, W[None], MU[None], SD[None], SUPPORT)[0].sum(axis=0)


def test_the_drawn_peak_is_the_models_peak() -> None:
    fine = np.linspace(0.0, 20.0, 2_000_001)
    true_mode, true_max = fine[np.argmax(_pdf(fine))], _pdf(fine).max()
    even = np.linspace(*SUPPORT, 400)  # the former 1 mm/h grid: the narrow peak falls between points
    assert abs(even[np.argmax(_pdf(even))] - true_mode) > 2.0
    grid = adaptive_grid(W, MU, SD, SUPPORT, view=(0.0, 30.0), marks=(4.5, 4.0, 9.0, np.nan))
    assert np.all(np.diff(grid) > 0) and grid[0] >= 0.0 and grid[-1] <= 400.0
    drawn = _pdf(grid)
    assert abs(grid[np.argmax(drawn)] - true_mode) < 0.25 * SD[0]
    assert drawn.max() == pytest.approx(true_max, rel=0.01)
    assert {4.0, 4.5, 9.0} <= set(grid.tolist())
    # Every zoom level: around the narrow expert points are at most a quarter sd apart.
    near = grid[np.abs(grid - MU[0]) < 5 * SD[0]]
    assert np.diff(near).max() <= 0.25 * SD[0] + 1e-12


def test_quantiles_are_exact() -> None:
    fine = np.linspace(*SUPPORT, 4_000_001)
    cdf = np.cumsum(_pdf(fine)) * (fine[1] - fine[0])
    lo, mid, hi = mixture_quantiles(W[None], MU[None], SD[None], SUPPORT, (0.05, 0.5, 0.95))
    for q, got in ((0.05, lo[0]), (0.5, mid[0]), (0.95, hi[0])):
        assert got == pytest.approx(fine[np.searchsorted(cdf, q)], abs=2e-3)
        assert mixture_cdf(np.array([got]), W[None], MU[None], SD[None], SUPPORT)[0] == pytest.approx(q, abs=1e-3)
    # A component near the support's edge is renormalized on it, as the model's pdf is.
    edge = mixture_quantiles(np.array([[1.0]]), np.array([[0.5]]), np.array([[2.0]]), SUPPORT, (0.5,))[0][0]
    assert 0.5 < edge < 2.5
