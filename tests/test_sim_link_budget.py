"""The simulator's rain echoes against an independent formulation of the same link budget.

The simulator never draws the drops of a frame: it tabulates, per rain rate, the Poisson process of
*detectable* echoes along a beam (``rain.DetectionTable``: single drops above the threshold, and
pulse cells whose sub-threshold drops add up past it) and samples that. Here the same physics is
written again from the sensor's parameters alone, the brute-force way: every drop of every beam is
drawn (Poisson number in a box around the beam, positions uniform, diameters from the normalized
Marshall-Palmer distribution evaluated on its own grid), its echo computed from the link budget
(Gaussian beam, covered fraction, drop backscatter, two-way extinction, receiver form factor), and
the detections counted: single drops over the threshold, and fixed pulse cells whose summed
sub-threshold echoes reach it. Counts per beam and the radial profile must agree within the
sampling error of the draws (tolerances below).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rainfall_core.simulation.rain import DetectionTable, make_dsd
from rainfall_core.simulation.sensors import load_sensor

R_MAX_M = 15.0    # beyond 15 m the table holds < 0.5 % of the echoes at these rates
K_SIGMA = 2.5     # drops farther off-axis than 2.5 beam radii return < exp(-12.5) of the axis power
EDGES_M = np.array([1.0, 2.0, 3.0, 5.0, 8.0, R_MAX_M])


def _mp_sampler(rate_mmh: float, d_max_mm: float = 6.0):
    """Total drops per m^3, extinction (1/m) and a diameter sampler of Marshall-Palmer drops
    whose fall-speed integral is ``rate_mmh`` (written here from the formulas, not the module)."""
    d = np.linspace(0.0, d_max_mm, 60001)
    lam = 4.1 * rate_mmh ** -0.21
    n = 8000.0 * np.exp(-lam * d)
    v = np.maximum(9.65 - 10.3 * np.exp(-0.6 * d), 0.0)
    implied = 6.0 * math.pi * 1e-4 * np.trapezoid(v * d ** 3 * n, d)
    n *= rate_mmh / implied  # the drops carry their label
    total = float(np.trapezoid(n, d))
    alpha = float(np.trapezoid(2.0 * math.pi * (d * 1e-3) ** 2 / 4.0 * n, d))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (n[1:] + n[:-1]) * np.diff(d))])
    cdf /= cdf[-1]
    return total, alpha, lambda u: np.interp(u, cdf, d)


def brute_force_echoes(rate_mmh: float, n_beams: int, rng: np.random.Generator) -> np.ndarray:
    """Ranges (m) of the echoes of ``n_beams`` unobstructed VLS-128 beams, every drop drawn."""
    s = load_sensor("vls128")
    total, alpha, draw_d = _mp_sampler(rate_mmh)
    eta = 2.0 * math.pi / (18.8 * ((1.33 - 1.0) / (1.33 + 1.0)) ** 2)  # lidar ratio of water drops, 905 nm
    r_full = s.range_10pct_m * math.sqrt(s.near_floor / 0.1)
    threshold = 0.1 / s.range_10pct_m ** 2  # a 10 % target at its stated range

    def radii(r):
        return (0.5 * (s.aperture_m + s.divergence_h_rad * r), 0.5 * (s.aperture_m + s.divergence_v_rad * r))

    grid = np.linspace(s.min_range_m, R_MAX_M, 4001)
    wh, wv = radii(grid)
    box = (2 * K_SIGMA) ** 2 * wh * wv  # cross-section of the sampling box (m^2)
    vcum = np.concatenate([[0.0], np.cumsum(0.5 * (box[1:] + box[:-1]) * np.diff(grid))])
    cell = s.pulse_length_m
    out = []
    for start in range(0, n_beams, 2000):
        nb = min(2000, n_beams - start)
        counts = rng.poisson(total * vcum[-1], nb)
        beam = np.repeat(np.arange(nb), counts)
        r = np.interp(rng.random(len(beam)) * vcum[-1], vcum, grid)
        h, v = radii(r)
        x = (rng.random(len(r)) * 2 - 1) * K_SIGMA * h
        y = (rng.random(len(r)) * 2 - 1) * K_SIGMA * v
        d_m = draw_d(rng.random(len(r))) * 1e-3
        covered = 2.0 * d_m ** 2 / ((2 * h) * (2 * v)) * np.exp(-2.0 * (x ** 2 / h ** 2 + y ** 2 / v ** 2))
        form = np.minimum((r / r_full) ** 2, 1.0)
        power = eta * ((1.33 - 1.0) / (1.33 + 1.0)) ** 2 * covered * np.exp(-2 * alpha * r) * form / r ** 2
        single = power > threshold
        out.append(r[single])
        # Pulse cells of fixed length: the sub-threshold echoes of one cell add up.
        k = np.floor((r - s.min_range_m) / cell).astype(np.int64)
        n_cells = int(np.ceil((R_MAX_M - s.min_range_m) / cell))
        sums = np.bincount(beam * n_cells + k, weights=np.where(single, 0.0, power), minlength=nb * n_cells)
        hit = np.flatnonzero(sums >= threshold)
        out.append(s.min_range_m + (hit % n_cells + rng.random(len(hit))) * cell)
    return np.concatenate(out)


@pytest.mark.slow
@pytest.mark.parametrize("rate_mmh, n_beams", [(15.0, 120_000), (50.0, 30_000)])
def test_detection_table_matches_a_brute_force_draw_of_every_drop(rate_mmh: float, n_beams: int) -> None:
    rng = np.random.default_rng(int(rate_mmh))
    brute = brute_force_echoes(rate_mmh, n_beams, rng)
    table = DetectionTable(load_sensor("vls128"), make_dsd("marshall-palmer", rate_mmh))
    expected = np.interp(R_MAX_M, table.range_m, table.cum_per_beam) * n_beams
    # Counts: Poisson sampling error of a few hundred to a thousand echoes, plus the fixed-cell vs
    # sliding-cell difference of the cell sums: 12 %.
    assert len(brute) == pytest.approx(expected, rel=0.12), (len(brute), expected)
    # Radial profile: the share of echoes per range bin, within 0.06 (sampling error ~0.02-0.03).
    cum = np.interp(EDGES_M, table.range_m, table.cum_per_beam)
    want = np.diff(cum) / cum[-1]
    have = np.histogram(brute, EDGES_M)[0] / len(brute)
    np.testing.assert_allclose(have, want, atol=0.06)
    # ... and what a frame draws from the table has the same profile.
    _, r, _, _ = table.sample(np.random.default_rng(99), n_beams)
    drawn = np.histogram(r[r < R_MAX_M], EDGES_M)[0] / max(int(np.sum(r < R_MAX_M)), 1)
    np.testing.assert_allclose(drawn, want, atol=0.06)
