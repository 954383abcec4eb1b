"""A stationary laser disdrometer (OTT Parsivel class) logging the rain rate at its post.

Each reading integrates the rate at the disdrometer's post (``RateSchedule.local_rate``: the
shared fluctuation plus the local one) over its interval (10 s at 0.1 Hz), counts the drops
that cross the beam, then applies the instrument's systematic error and accuracy:

    reading = counted(mean_rate) * (1 + bias(mean_rate)) * (1 + accuracy_rel / 2 * N(0, 1))

Drop counting (``counting_noise``): the drops crossing the sampling area ``A`` (54 cm^2 for a
Parsivel) in the interval ``T`` are a Poisson number with mean ``A T int N(D) v(D) dD``
(drop size distribution ``N`` at the mean rate, Atlas fall speed ``v``), with diameters drawn
from ``N(D) v(D)``; the counted rate is their summed volume over ``A T``. Its relative spread
is ``sqrt(E[D^6] / (n E[D^3]^2))`` (:attr:`DropFlux.relative_sd`): for Marshall-Palmer at 10 s,
about 290 drops and 16 % at 15 mm/h, 385 drops and 14 % at 30, 475 drops and 12.5 % at 50 (a
few large drops carry most of the volume). A shorter interval or a smaller area means fewer
drops and more noise.

``accuracy_rel`` is the rated accuracy (+-5 %), taken as a 2-sigma band, for the errors of
sizing and timing each drop. ``bias`` is an optional overestimation, piecewise linear in the
rate (laser disdrometers are reported to overestimate by 19-37 %, most at high rates: the
paper's "300+ mm/h" read closer to 400). Readings are rounded to 0.001 mm/h, the instrument's
resolution.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass

import numpy as np

from rainfall_core.fileio import atomic_write_text
from rainfall_core.simulation.rain import facility_d0_mm, fall_speed_mps, make_dsd
from rainfall_core.simulation.schedule import RateSchedule

TIME_COLUMN = "time"
RATE_COLUMN = "rain_rate_mmh"


@dataclass(frozen=True)
class DisdrometerModel:
    """Instrument settings: reading interval, accuracy, an overestimation table and drop counting.

    ``overestimate``: ((rate_mmh, relative bias), ...) sorted by rate; empty means unbiased.
    ``sampling_area_cm2``: the beam's sampling area; ``counting_noise``: draw the drops of each
    reading (False: the reading is the mean rate itself). ``dsd``, ``gamma_mu``,
    ``max_diameter_mm``, ``facility_d0_mm``: the drop size distribution counted (the preset's
    ``[rain]`` settings). ``stamp``: where in its interval the logger stamps a reading (``end``,
    as loggers and a Parsivel's telegrams do; ``start``; ``mid``).
    """

    interval_s: float = 10.0
    accuracy_rel: float = 0.05
    overestimate: tuple[tuple[float, float], ...] = ()
    sampling_area_cm2: float = 54.0
    counting_noise: bool = True
    dsd: str = "marshall-palmer"
    gamma_mu: float = 2.0
    max_diameter_mm: float = 6.0
    facility_d0_mm: tuple[tuple[float, float], ...] = ()
    stamp: str = "end"

    def bias(self, rate_mmh: np.ndarray) -> np.ndarray:
        """Relative bias at ``rate_mmh``."""
        r = np.asarray(rate_mmh, dtype=float)
        if not self.overestimate:
            return np.zeros_like(r)
        xs = np.array([p[0] for p in self.overestimate])
        ys = np.array([p[1] for p in self.overestimate])
        return np.interp(r, xs, ys)


@dataclass(frozen=True)
class DropFlux:
    """The drops crossing the sampling area during one interval at one rate.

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


def drop_flux(model: DisdrometerModel, rate_mmh: float, *, grid: int = 600) -> DropFlux:
    """Number flux and diameter distribution of the drops the instrument counts at ``rate_mmh`` (> 0)."""
    d0 = facility_d0_mm(model.facility_d0_mm, rate_mmh) if model.dsd == "facility" else None
    dsd = make_dsd(model.dsd, rate_mmh, mu=model.gamma_mu, d_max_mm=model.max_diameter_mm, d0_mm=d0)
    d = np.linspace(0.0, model.max_diameter_mm, grid)
    flux = dsd.density(d) * fall_speed_mps(d)  # drops m^-2 s^-1 mm^-1
    # Cumulative trapezoid: the inverse CDF below samples the piecewise-linear density exactly enough.
    cum = np.concatenate(([0.0], np.cumsum(0.5 * (flux[1:] + flux[:-1]) * np.diff(d))))
    total = float(cum[-1])
    count = total * model.sampling_area_cm2 * 1e-4 * model.interval_s
    m3 = float(np.trapezoid(flux * d ** 3, d) / total)
    m6 = float(np.trapezoid(flux * d ** 6, d) / total)
    return DropFlux(d_mm=d, cdf=cum / total, expected_count=count, m3_mm3=m3, m6_mm6=m6)


def counted_rate(model: DisdrometerModel, rate_mmh: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What the instrument counts when the mean rate over each interval is ``rate_mmh`` (K,).

    Per reading: a Poisson number of drops crossing the beam (``area * interval * int N v dD``),
    diameters drawn from ``N(D) v(D)``, rate = summed drop volume / (area * interval). The sum is
    normalised by the distribution's own volume flux, so the counted rate is unbiased: its mean
    is ``rate_mmh`` whatever the truncation of the distribution, and only the spread remains.
    """
    r = np.asarray(rate_mmh, dtype=float)
    out = np.zeros(r.shape)
    for k, rate in enumerate(r):
        if not rate > 0:
            continue
        f = drop_flux(model, float(rate))
        n = int(rng.poisson(f.expected_count))
        if n == 0:
            continue
        d = np.interp(rng.random(n), f.cdf, f.d_mm)
        out[k] = rate * float(np.sum(d ** 3)) / (f.expected_count * f.m3_mm3)
    return out


def disdrometer_log(model: DisdrometerModel, schedule: RateSchedule, t_start_s: float, t_end_s: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Readings between ``t_start_s`` and ``t_end_s``.

    Each reading integrates the rate at the disdrometer's post (shared and local fluctuation,
    :meth:`RateSchedule.local_rate`) over its interval, then counts drops (``counting_noise``),
    then applies the bias and the instrument accuracy.

    Returns:
        t_s (K,) reading times as the logger stamps them (``model.stamp``: the end of each
        integration interval by default), rate_mmh (K,).
    """
    n = int(np.floor((t_end_s - t_start_s) / model.interval_s))
    t = t_start_s + model.interval_s * (np.arange(n) + 1)  # interval ends
    true = schedule.mean_rate(t - model.interval_s, t, local=True)
    measured = counted_rate(model, true, rng) if model.counting_noise else true
    noise = rng.standard_normal(n) * model.accuracy_rel / 2.0
    reading = np.maximum(measured * (1.0 + model.bias(true)) * (1.0 + noise), 0.0)
    shift = {"end": 0.0, "mid": -0.5, "start": -1.0}[model.stamp] * model.interval_s
    return t + shift, np.round(reading, 3)


def write_disdrometer_csv(path: str | os.PathLike[str], t_s: np.ndarray, rate_mmh: np.ndarray) -> None:
    """Write ``time,rain_rate_mmh`` rows (unix seconds, mm/h) atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([TIME_COLUMN, RATE_COLUMN])
    for t, r in zip(t_s, rate_mmh):
        w.writerow([f"{t:.3f}", f"{r:.3f}"])
    atomic_write_text(path, buf.getvalue())
