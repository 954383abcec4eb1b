"""Drop size distributions, fall speed and the drops crossing an area: the rain physics shared by
the simulator (:mod:`rainfall_core.simulation`) and the counting-noise estimate of real
disdrometer logs (:mod:`rainfall_core.preprocess.counting_noise`).

Units: drop diameter ``D`` in mm, number densities in m^-3 mm^-1, rates in mm/h.

Every distribution is normalized so the drops carry their label: the rate integral
``R = 6 pi 1e-4 int v(D) D^3 N(D) dD`` (Atlas et al. 1973 fall speed) equals the rate asked for.
``marshall-palmer``: ``N(D) = N0 exp(-Lambda D)``, ``Lambda = 4.1 R^-0.21`` (Marshall & Palmer
1948), ``N0`` scaled from 8000 so the drops carry R (the textbook 8000 carries 1.13-1.15 R with
the Atlas fall speed). ``gamma``: ``N(D) = N0 D^mu exp(-Lambda D)``, ``N0 = 6e4 exp(3.2 mu)``
m^-3 cm^(-1-mu) (Ulbrich 1983), ``Lambda`` solved for R. ``facility``: nozzle rain, a gamma
distribution of shape ``mu`` whose median volume diameter ``D0`` is given per rate (a table of
the facility's drop sizes; ``Lambda = (3.67 + mu) / D0``), ``N0`` solved for R. Cut at ``D_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from rainfall_core.errors import ConfigError

DSD_KINDS = ("marshall-palmer", "gamma", "facility")


def fall_speed_mps(d_mm: np.ndarray) -> np.ndarray:
    """Terminal fall speed (m/s) of drops of diameter ``d_mm`` (Atlas et al. 1973), >= 0."""
    return np.maximum(9.65 - 10.3 * np.exp(-0.6 * np.asarray(d_mm, dtype=float)), 0.0)


@dataclass(frozen=True)
class DropSizeDistribution:
    """A truncated drop size distribution at one rain rate.

    Attributes:
        kind: ``marshall-palmer`` or ``gamma``.
        rate_mmh: the rain rate it represents.
        n0: intercept (m^-3 mm^-1-mu).
        mu: shape (0 for Marshall-Palmer).
        lam_per_mm: slope Lambda (mm^-1).
        d_max_mm: largest drop (distribution cut there).
    """

    kind: str
    rate_mmh: float
    n0: float
    mu: float
    lam_per_mm: float
    d_max_mm: float

    def density(self, d_mm: np.ndarray) -> np.ndarray:
        """N(D) in m^-3 mm^-1 (0 beyond ``d_max_mm``)."""
        d = np.asarray(d_mm, dtype=float)
        out = self.n0 * np.power(d, self.mu) * np.exp(-self.lam_per_mm * d)
        return np.where((d >= 0) & (d <= self.d_max_mm), out, 0.0)

    def _grid(self, n: int = 2000) -> np.ndarray:
        return np.linspace(0.0, self.d_max_mm, n)

    def total_per_m3(self) -> float:
        """Drops per cubic metre."""
        d = self._grid()
        return float(np.trapezoid(self.density(d), d))

    def extinction_per_m(self) -> float:
        """Extinction coefficient alpha (m^-1): sum of twice the geometric cross-sections."""
        d = self._grid()
        return float(np.trapezoid(2.0 * np.pi * (d * 1e-3) ** 2 / 4.0 * self.density(d), d))

    def implied_rate_mmh(self) -> float:
        """The rain rate this distribution carries (mm/h), from the fall-speed integral."""
        d = self._grid()
        return float(6.0 * np.pi * 1e-4 * np.trapezoid(fall_speed_mps(d) * d ** 3 * self.density(d), d))

    def mean_diameter_mm(self) -> float:
        d = self._grid()
        n = self.density(d)
        return float(np.trapezoid(d * n, d) / np.trapezoid(n, d))


def make_dsd(kind: str, rate_mmh: float, *, mu: float = 2.0, d_max_mm: float = 6.0,
             d0_mm: float | None = None) -> DropSizeDistribution:
    """The drop size distribution of ``kind`` at ``rate_mmh`` (> 0), carrying exactly that rate.

    ``d0_mm``: median volume diameter of a ``facility`` distribution (required for it).
    """
    if not rate_mmh > 0:
        raise ConfigError(f"rain rate must be > 0 mm/h for a drop size distribution, got {rate_mmh}")
    if kind == "marshall-palmer":
        return _marshall_palmer(float(rate_mmh), float(d_max_mm))
    if kind == "gamma":
        return _gamma_dsd(float(rate_mmh), float(mu), float(d_max_mm))
    if kind == "facility":
        if d0_mm is None or not d0_mm > 0:
            raise ConfigError("a facility drop size distribution needs its median volume diameter (d0_mm > 0)")
        return _facility_dsd(float(rate_mmh), float(mu), float(d_max_mm), float(d0_mm))
    raise ConfigError(f"unknown drop size distribution '{kind}' (known: {', '.join(DSD_KINDS)})")


def _normalized(dsd: DropSizeDistribution) -> DropSizeDistribution:
    """``dsd`` with N0 scaled so that its fall-speed integral is its rate (the drops carry the label)."""
    implied = dsd.implied_rate_mmh()
    return DropSizeDistribution(dsd.kind, dsd.rate_mmh, dsd.n0 * dsd.rate_mmh / implied, dsd.mu, dsd.lam_per_mm,
                                dsd.d_max_mm)


@lru_cache(maxsize=4096)
def _marshall_palmer(rate_mmh: float, d_max_mm: float) -> DropSizeDistribution:
    return _normalized(DropSizeDistribution("marshall-palmer", rate_mmh, 8000.0, 0.0, 4.1 * rate_mmh ** -0.21,
                                            d_max_mm))


@lru_cache(maxsize=4096)
def _facility_dsd(rate_mmh: float, mu: float, d_max_mm: float, d0_mm: float) -> DropSizeDistribution:
    # Median volume diameter of a gamma distribution: Lambda D0 = 3.67 + mu (Ulbrich 1983).
    return _normalized(DropSizeDistribution("facility", rate_mmh, 1.0, mu, (3.67 + mu) / d0_mm, d_max_mm))


@lru_cache(maxsize=4096)
def _gamma_dsd(rate_mmh: float, mu: float, d_max_mm: float) -> DropSizeDistribution:
    # Ulbrich (1983): N0 = 6e4 exp(3.2 mu) m^-3 cm^(-1-mu); converted to mm^(-1-mu).
    n0 = 6.0e4 * math.exp(3.2 * mu) * 10.0 ** (-1.0 - mu)

    def excess(lam: float) -> float:
        return DropSizeDistribution("gamma", rate_mmh, n0, mu, lam, d_max_mm).implied_rate_mmh() - rate_mmh

    lam = brentq(excess, 0.05, 200.0, xtol=1e-9)
    return DropSizeDistribution("gamma", rate_mmh, n0, mu, float(lam), d_max_mm)


def facility_d0_mm(table: tuple[tuple[float, float], ...], rate_mmh: float) -> float:
    """Median volume diameter (mm) at ``rate_mmh`` from a ((rate_mmh, d0_mm), ...) table, linear in
    between and constant beyond its ends."""
    if not table:
        raise ConfigError("a facility drop size distribution needs [rain] facility_d0_mm = [[rate_mmh, d0_mm], ...]")
    xs = np.array([p[0] for p in table], dtype=float)
    ys = np.array([p[1] for p in table], dtype=float)
    return float(np.interp(rate_mmh, xs, ys))


@dataclass(frozen=True)
class DropFlux:
    """The drops crossing a sampling area during one interval at one rate.

    Attributes:
        d_mm: (G,) diameter grid.
        cdf: (G,) cumulative distribution of the diameters of crossing drops, ``N(D) v(D)``.
        expected_count: mean number of drops crossing ``area * interval``.
        m3_mm3, m6_mm6: mean of ``D^3`` and ``D^6`` over crossing drops.
    """

    d_mm: np.ndarray
    cdf: np.ndarray
    expected_count: float
    m3_mm3: float
    m6_mm6: float

    @property
    def relative_sd(self) -> float:
        """Relative standard deviation of the counted rate (compound Poisson: ``sqrt(E[V^2] / (n E[V]^2))``)."""
        if self.expected_count <= 0:
            return 0.0
        return float(np.sqrt(self.m6_mm6 / (self.expected_count * self.m3_mm3 ** 2)))


def crossing_drops(dsd: DropSizeDistribution, *, area_cm2: float, interval_s: float, grid: int = 600) -> DropFlux:
    """Number flux and diameter distribution of the drops of ``dsd`` crossing ``area_cm2`` in ``interval_s``."""
    d = np.linspace(0.0, dsd.d_max_mm, grid)
    flux = dsd.density(d) * fall_speed_mps(d)  # drops m^-2 s^-1 mm^-1
    # Cumulative trapezoid: the inverse CDF of counted_rate samples the piecewise-linear density exactly enough.
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (flux[1:] + flux[:-1]) * np.diff(d))))
    total = float(cum[-1])
    count = total * area_cm2 * 1e-4 * interval_s
    m3 = float(np.trapezoid(flux * d ** 3, d) / total)
    m6 = float(np.trapezoid(flux * d ** 6, d) / total)
    return DropFlux(d_mm=d, cdf=cum / total, expected_count=count, m3_mm3=m3, m6_mm6=m6)
