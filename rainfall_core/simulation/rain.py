"""Rain: drop size distributions, extinction, and the detectable-drop process of one beam.

Units: drop diameter ``D`` in mm, number densities in m^-3 mm^-1, ranges in m, rates in mm/h.

Physics (rain and lidar literature; every parameter has its source or is marked an assumption):

* Drop size distribution, normalized so the drops carry their label: the rate integral
  ``R = 6 pi 1e-4 int v(D) D^3 N(D) dD`` (Atlas et al. 1973 fall speed) equals the rate asked for.
  ``marshall-palmer``: ``N(D) = N0 exp(-Lambda D)``, ``Lambda = 4.1 R^-0.21`` (Marshall & Palmer
  1948), ``N0`` scaled from 8000 so the drops carry R (the textbook 8000 carries 1.13-1.15 R with
  the Atlas fall speed). ``gamma``: ``N(D) = N0 D^mu exp(-Lambda D)``, ``N0 = 6e4 exp(3.2 mu)``
  m^-3 cm^(-1-mu) (Ulbrich 1983), ``Lambda`` solved for R. ``facility``: nozzle rain, a gamma
  distribution of shape ``mu`` whose median volume diameter ``D0`` is given per rate (a table of
  the facility's drop sizes; ``Lambda = (3.67 + mu) / D0``), ``N0`` solved for R. Cut at ``D_max``.
* Extinction (geometric optics, efficiency 2): ``alpha = int 2 (pi D^2 / 4) N(D) dD``;
  two-way transmission ``T(r) = exp(-2 alpha r)``.
* A drop at range ``r`` in a Gaussian beam, at squared radial offset ``q = 2 s^2 / w^2`` from the
  axis, returns ``P = 2 P0 exp(-q)`` with
  ``P0 = eta * R_F * D^2 / (b_h b_v) * T(r) W G(r) / r^2``: Fresnel reflectance ``R_F`` of water,
  covered beam fraction ``D^2 / (b_h b_v)`` (beam diameters ``b`` from aperture and divergence,
  ``sensors``), wet-window transmission ``W``, receiver form factor ``G`` (``sensors``). ``eta``
  converts the drop's backscatter to the Lambertian units of the detector threshold: ``1/4`` for
  the specular ray of a sphere alone (spread over 4 pi). A spherical water droplet backscatters
  far more (axial rays and glory): its lidar ratio at 905 nm is S = 18.8 sr (O'Connor et al.,
  J. Atmos. Oceanic Technol. 21, 2004), i.e. ``dsigma/dOmega(180) = 2 pi a^2 / S`` and
  ``eta = 2 pi / (S R_F) = 16.6``. Raindrops below ~2 mm are close to spheres (axis ratio > 0.93,
  Beard & Chuang 1987); larger ones flatten and lose part of the glory. ``eta`` = 16.6 is the
  default (assumption, plausible 0.25-17); the drop's calibrated reflectivity is
  ``2 eta R_F D^2 / (b_h b_v) exp(-q)`` (no range or form factor in it: the sensor removes both),
  and a drop is detected when it exceeds the sensor's reflectivity threshold at its range
  (``SensorModel.reflectivity_threshold``: ``near_floor`` in the near field), i.e. when
  ``q < Q(D, r) = ln(2 P0 / P_th)``.
* A laser pulse illuminates a whole range cell (``pulse_length_m``) at once and the receiver
  integrates the echoes of all drops in it, so sub-threshold drops can add up to a detection
  (:class:`DetectionTable`, cell sums); in the near field, where the threshold is a reflectivity
  floor, they rarely do.
* Drops are a Poisson process in space, independent frame to frame (they fall 0.2-0.9 m in
  100 ms). Uniform offsets in the beam's cross-section make ``q`` uniform with area element
  ``A(r) dq`` (``A = pi b_h b_v / 8``: ``b`` is the 1/e^2 diameter, twice the radius ``w`` of
  ``q = 2 (x^2 / w_h^2 + y^2 / w_v^2)``), so the detectable drops along one beam form a Poisson
  process with intensity ``A(r) int N(D) Q(D, r)+ dD`` per metre. :class:`DetectionTable`
  tabulates that once per rate; sampling a frame draws only the detectable drops, their ranges by
  inverse CDF and their diameters from the conditional distribution at that range.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq

from rainfall_core.errors import ConfigError
from rainfall_core.simulation.sensors import SensorModel

WATER_INDEX = 1.33
FRESNEL_WATER = ((WATER_INDEX - 1.0) / (WATER_INDEX + 1.0)) ** 2  # ~0.020 at normal incidence
#: Lidar ratio of spherical water droplets at 905 nm (sr), O'Connor et al. 2004.
WATER_LIDAR_RATIO_SR = 18.8
#: Backscatter efficiency of a spherical water drop in the Lambertian units of the threshold.
BACKSCATTER_EFFICIENCY = 2.0 * math.pi / (WATER_LIDAR_RATIO_SR * FRESNEL_WATER)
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


# The cell-sum channel: drops farther off the beam axis than exp(-Q_MAX) of the axis power add
# nothing measurable; the sum is tabulated on CELL_ROWS ranges with GRID_PER_THRESHOLD bins per
# detector threshold (drops under half a bin enter as their mean: there are many and they are tiny).
Q_MAX = 8.0
CELL_ROWS = 48
GRID_PER_THRESHOLD = 128
SUM_QUANTILES = 33


class DetectionTable:
    """The detectable rain echoes of one beam at one rain rate, tabulated on a range grid.

    Two channels, both Poisson processes along the beam:

    * single drops: one drop's echo exceeds the threshold (module docstring);
    * cell sums: a laser pulse of length ``pulse_length_m`` illuminates every drop of a range
      cell at once and the receiver integrates their echoes, so several drops that are each below
      the threshold can add up to a detection. Per cell the sum of the sub-threshold echoes is a
      compound Poisson variable (drops placed uniformly over the Gaussian cross-section, sizes from
      the DSD); its tail above the threshold, computed by FFT, gives the probability ``P`` that
      the cell returns an echo, i.e. a Poisson rate of ``-ln(1 - P) / pulse_length_m`` per metre,
      capped at one echo per cell (so even a fog-like wall of echoes stays bounded). The echo's
      power is drawn from the sum's conditional distribution above the threshold. Unlike a
      single drop's echo, which falls as ``r^-4`` once the beam is wider than the drop, a cell's
      summed echo falls only as ``r^-2`` (the drops in a cell grow with the beam's area): this
      channel's share of the echoes grows with the range (11-18 % of all at 15-50 mm/h).

    Args:
        sensor: the lidar (beam geometry, receiver form factor, threshold, pulse length).
        dsd: drop size distribution at the rate.
        backscatter_efficiency: ``eta`` of the module docstring.
        max_range_m: farthest range tabulated (detectable drops beyond are negligible).
        n_range, n_diam: grid sizes.

    Attributes:
        range_m (R,), cum_per_beam (R,): expected detections per beam closer than each range.
        density_per_m (R,): detections per metre of beam (both channels);
        single_per_m (R,), cell_sum_per_m (R,): the two channels.
        alpha_per_m: extinction coefficient.
    """

    def __init__(self, sensor: SensorModel, dsd: DropSizeDistribution, *,
                 backscatter_efficiency: float = BACKSCATTER_EFFICIENCY,
                 max_range_m: float = 25.0, n_range: int = 600, n_diam: int = 240) -> None:
        self.sensor = sensor
        self.dsd = dsd
        self.eta = float(backscatter_efficiency)
        self.alpha_per_m = dsd.extinction_per_m()
        self.window = sensor.window_transmission(dsd.rate_mmh)
        self.threshold = sensor.threshold
        r = np.linspace(sensor.min_range_m, max(max_range_m, sensor.min_range_m + 1.0), n_range)
        d = np.linspace(0.0, dsd.d_max_mm, n_diam + 1)
        dc = 0.5 * (d[1:] + d[:-1])  # cell centres
        self.range_m = r
        self.diam_edges_mm = d
        q = self.q_max(dc[None, :], r[:, None])  # (R, Dn)
        area = np.pi * np.prod(sensor.beam_widths_m(r, dsd.rate_mmh), axis=0) / 8.0  # (R,) m^2 per unit q
        per_cell = dsd.density(dc)[None, :] * q * np.diff(d)[None, :]  # drops m^-3 per unit q, per D cell
        self.single_per_m = area * per_cell.sum(axis=1)  # detectable single drops per metre of beam
        rows = np.linspace(r[0], r[-1], CELL_ROWS)
        cell_rate, self._sum_quantiles = self._cell_sums(rows)
        self._sum_rows = rows
        self.cell_sum_per_m = np.interp(r, rows, cell_rate)
        dens_r = self.single_per_m + self.cell_sum_per_m
        self.density_per_m = dens_r
        self.cum_per_beam = np.concatenate([[0.0], np.cumsum(0.5 * (dens_r[1:] + dens_r[:-1]) * np.diff(r))])
        row = per_cell.sum(axis=1, keepdims=True)
        cdf = np.cumsum(per_cell, axis=1) / np.where(row > 0, row, 1.0)
        cdf[row[:, 0] <= 0] = np.linspace(0, 1, n_diam + 1)[1:]  # unused rows: any monotone table
        self._cdf = np.concatenate([np.zeros((len(r), 1)), cdf], axis=1)  # (R, Dn+1) over edges
        # Row-offset flattening turns per-row inverse-CDF lookups into one searchsorted.
        self._cdf_flat = (self._cdf + np.arange(len(r))[:, None] * 2.0).reshape(-1)

    def _cell_sums(self, rows: np.ndarray, n_diam: int = 96, n_q: int = 48) -> tuple[np.ndarray, np.ndarray]:
        """Per range in ``rows``: cell-sum detections per metre (Rc,) and the quantiles (Rc, SUM_QUANTILES)
        of the summed power above the threshold, in units of the threshold."""
        th = self.threshold
        cell = self.sensor.pulse_length_m
        levels = np.linspace(0.0, 1.0, SUM_QUANTILES)
        rate = np.zeros(len(rows))
        quant = np.ones((len(rows), SUM_QUANTILES))
        if cell <= 0:
            return rate, quant
        d = np.linspace(0.0, self.dsd.d_max_mm, n_diam + 1)
        dc = 0.5 * (d[1:] + d[:-1])
        nd = self.dsd.density(dc) * np.diff(d)  # drops m^-3 per diameter cell
        decay = np.exp(-(np.arange(n_q) + 0.5) / n_q * Q_MAX)
        area = np.pi * np.prod(self.sensor.beam_widths_m(rows, self.dsd.rate_mmh), axis=0) / 8.0
        p0 = self.p0(dc[None, :], rows[:, None])  # (Rc, Dn)
        h = th / GRID_PER_THRESHOLD
        for k in range(len(rows)):
            p = (2.0 * p0[k][:, None] * decay[None, :]).reshape(-1)
            w = np.repeat(nd * area[k] * cell * (Q_MAX / n_q), n_q)  # expected drops per (D, q) cell
            sub = p < th  # drops above the threshold are the single-drop channel
            p, w = p[sub], w[sub]
            idx = np.floor(p / h + 0.5).astype(np.int64)
            tiny = idx == 0
            shift = float(np.dot(p[tiny], w[tiny]))
            p, w, idx = p[~tiny], w[~tiny], idx[~tiny]
            lam = float(w.sum())
            # A cell whose tiny drops alone reach the threshold always returns (a fog-like wall);
            # cut = 0 then takes the whole distribution.
            cut = max(int(math.ceil((th - shift) / h - 0.5)), 0)
            if lam <= 0.0:
                if cut == 0:
                    rate[k] = 1.0 / cell
                    quant[k] = max(shift / th, 1.0)
                continue
            spread = math.sqrt(float(np.dot(p * p, w)))
            top = (float(np.dot(p, w)) + 12.0 * spread + 2.0 * th) / h
            n = 1 << max(int(math.ceil(math.log2(max(top, 4.0 * GRID_PER_THRESHOLD)))), 1)
            pmf = np.bincount(idx, weights=w / lam, minlength=n)[:n]
            total = np.fft.irfft(np.exp(lam * (np.fft.rfft(pmf) - 1.0)), n=n)
            tail_pmf = np.maximum(total[cut:], 0.0)
            tail = float(tail_pmf.sum())
            if not tail > 1e-12:
                continue
            rate[k] = min(-math.log1p(-min(tail, 1.0 - 1e-12)), 1.0) / cell
            cdf = np.cumsum(tail_pmf) / tail
            values = (np.arange(cut, n) * h + shift) / th
            quant[k] = np.maximum(np.interp(levels, cdf, values), 1.0)
        return rate, quant

    @property
    def per_beam(self) -> float:
        """Expected detections in one unobstructed beam (up to the table's end)."""
        return float(self.cum_per_beam[-1])

    def p0(self, d_mm: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """On-axis top-hat power ``P0`` of drops ``d_mm`` at ``range_m`` (broadcast shapes)."""
        bh, bv = self.sensor.beam_widths_m(range_m, self.dsd.rate_mmh)
        trans = np.exp(-2.0 * self.alpha_per_m * range_m) * self.sensor.form_factor(range_m) * self.window
        return self.eta * FRESNEL_WATER * (d_mm * 1e-3) ** 2 / (bh * bv) * trans / range_m ** 2

    def q_max(self, d_mm: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """Detectable squared offset ``Q = ln(2 P0 / P_th)``, clipped at 0."""
        with np.errstate(divide="ignore"):
            return np.maximum(np.log(2.0 * self.p0(d_mm, range_m) / self.threshold), 0.0)

    def sample(self, rng: np.random.Generator, n_beams: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Draw one frame's detectable rain echoes over ``n_beams`` unobstructed beams.

        Returns:
            beam (n,) int64, range_m (n,), diameter_mm (n,), power (n,) (received, > threshold).
            A cell-sum echo reports the diameter of the single drop that would return its power
            on the beam axis. Obstruction (a drop behind a wall) is applied by the caller, who
            knows the scene.
        """
        n = int(rng.poisson(self.per_beam * n_beams))
        beam = rng.integers(0, n_beams, size=n)
        u = rng.random(n) * self.per_beam
        rng_m = np.interp(u, self.cum_per_beam, self.range_m)
        row = np.clip(np.searchsorted(self.range_m, rng_m), 0, len(self.range_m) - 1)
        dens = self.density_per_m[row]
        summed = rng.random(n) * np.where(dens > 0, dens, 1.0) < self.cell_sum_per_m[row]
        v = rng.random(n)
        flat = np.searchsorted(self._cdf_flat, v + row * 2.0, side="right") - 1
        ncol = self._cdf.shape[1]
        col = np.clip(flat - row * ncol, 0, ncol - 2)
        lo = self._cdf[row, col]
        hi = self._cdf[row, col + 1]
        frac = np.where(hi > lo, (v - lo) / np.where(hi > lo, hi - lo, 1.0), 0.5)
        d = self.diam_edges_mm[col] + np.clip(frac, 0.0, 1.0) * (self.diam_edges_mm[col + 1] - self.diam_edges_mm[col])
        qmax = self.q_max(d, rng_m)
        q = rng.random(n) * qmax
        power = 2.0 * self.p0(d, rng_m) * np.exp(-q)
        if summed.any():
            k = np.clip(np.rint(np.interp(rng_m[summed], self._sum_rows, np.arange(len(self._sum_rows)))).astype(int),
                        0, len(self._sum_rows) - 1)
            pos = rng.random(int(summed.sum())) * (SUM_QUANTILES - 1)
            i = np.minimum(pos.astype(int), SUM_QUANTILES - 2)
            t = pos - i
            ratio = (1.0 - t) * self._sum_quantiles[k, i] + t * self._sum_quantiles[k, i + 1]
            power[summed] = self.threshold * np.maximum(ratio, 1.0 + 1e-9)
            unit = 2.0 * self.p0(np.ones(len(k)), rng_m[summed])  # axis echo of a 1 mm drop
            d[summed] = np.minimum(np.sqrt(power[summed] / unit), self.dsd.d_max_mm)
        # Cell-level discretization can put a drop a hair under the threshold: keep the process exact.
        ok = power > self.threshold
        return beam[ok], rng_m[ok], d[ok], power[ok]


class TableCache:
    """Detection tables per rain rate, quantized to ``step_rel`` so a fluctuating rate reuses them.

    A table holds ~2 MB (VLS-128) and takes ~13 ms to build. The rate wanders over tens of per
    cent around its set point but changes by about 1 % between frames, so a small
    least-recently-used set (``max_tables``, ~150 MB) covers the neighbourhood of the current rate
    and keeps memory bounded; 1 % steps change the rate by at most 0.5 %, far below the
    fluctuation and the disdrometer's noise.
    """

    def __init__(self, sensor: SensorModel, *, dsd_kind: str = "marshall-palmer", mu: float = 2.0,
                 d_max_mm: float = 6.0, backscatter_efficiency: float = BACKSCATTER_EFFICIENCY,
                 d0_table: tuple[tuple[float, float], ...] = (), step_rel: float = 0.01,
                 max_tables: int = 64) -> None:
        self.sensor = sensor
        self.dsd_kind = dsd_kind
        self.mu = mu
        self.d_max_mm = d_max_mm
        self.d0_table = d0_table
        self.eta = backscatter_efficiency
        self.step_rel = step_rel
        self.max_tables = max_tables
        self._tables: OrderedDict[int, DetectionTable] = OrderedDict()

    def key(self, rate_mmh: float) -> int:
        return int(round(math.log(max(rate_mmh, 1e-3)) / math.log1p(self.step_rel)))

    def get(self, rate_mmh: float) -> DetectionTable | None:
        """The table for ``rate_mmh`` (None when it does not rain)."""
        if rate_mmh <= 1e-3:
            return None
        k = self.key(rate_mmh)
        table = self._tables.get(k)
        if table is None:
            q_rate = math.exp(k * math.log1p(self.step_rel))
            dsd = make_dsd(self.dsd_kind, q_rate, mu=self.mu, d_max_mm=self.d_max_mm,
                           d0_mm=facility_d0_mm(self.d0_table, q_rate) if self.dsd_kind == "facility" else None)
            table = DetectionTable(self.sensor, dsd, backscatter_efficiency=self.eta)
            self._tables[k] = table
            while len(self._tables) > self.max_tables:
                self._tables.popitem(last=False)
        else:
            self._tables.move_to_end(k)
        return table


def facility_d0_mm(table: tuple[tuple[float, float], ...], rate_mmh: float) -> float:
    """Median volume diameter (mm) at ``rate_mmh`` from a ((rate_mmh, d0_mm), ...) table, linear in
    between and constant beyond its ends."""
    if not table:
        raise ConfigError("a facility drop size distribution needs [rain] facility_d0_mm = [[rate_mmh, d0_mm], ...]")
    xs = np.array([p[0] for p in table], dtype=float)
    ys = np.array([p[1] for p in table], dtype=float)
    return float(np.interp(rate_mmh, xs, ys))


def wet_reflectivity(rho: np.ndarray, cos_inc: np.ndarray, rate_mmh: float, *, wet_loss: float = 0.3,
                     wet_gloss: float = 1.0, saturation_mmh: float = 10.0) -> np.ndarray:
    """Effective diffuse reflectivity times cos(incidence) of a wetted surface.

    A water film absorbs part of the light (``wet_loss`` at full wetness) and makes the surface
    more specular, which sends less light back at grazing incidence (``cos^(1 + wet_gloss w)``).
    Wetness ``w = 1 - exp(-R / saturation_mmh)`` saturates in moderate rain; 0 when dry.
    """
    w = -math.expm1(-max(rate_mmh, 0.0) / saturation_mmh)
    c = np.clip(cos_inc, 0.0, 1.0)
    return rho * (1.0 - wet_loss * w) * np.power(c, 1.0 + wet_gloss * w)
