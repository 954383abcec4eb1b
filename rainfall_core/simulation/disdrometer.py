"""A stationary laser disdrometer (OTT Parsivel class) logging the experienced rain rate.

Each reading integrates the true rate over its interval (10 s at 0.1 Hz), then applies the
instrument's systematic error and noise:

    reading = mean_rate * (1 + bias(mean_rate)) * (1 + accuracy_rel / 2 * N(0, 1))

``accuracy_rel`` is the rated accuracy (+-5 %), taken as a 2-sigma band. ``bias`` is an optional
overestimation, piecewise linear in the rate (laser disdrometers are reported to overestimate
by 19-37 %, most at high rates: the paper's "300+ mm/h" read closer to 400). Readings are
rounded to 0.001 mm/h, the instrument's resolution.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass

import numpy as np

from rainfall_core.fileio import atomic_write_text
from rainfall_core.simulation.schedule import RateSchedule

TIME_COLUMN = "time"
RATE_COLUMN = "rain_rate_mmh"


@dataclass(frozen=True)
class DisdrometerModel:
    """Instrument settings: reading interval, accuracy and an overestimation table.

    ``overestimate``: ((rate_mmh, relative bias), ...) sorted by rate; empty means unbiased.
    """

    interval_s: float = 10.0
    accuracy_rel: float = 0.05
    overestimate: tuple[tuple[float, float], ...] = ()

    def bias(self, rate_mmh: np.ndarray) -> np.ndarray:
        """Relative bias at ``rate_mmh``."""
        r = np.asarray(rate_mmh, dtype=float)
        if not self.overestimate:
            return np.zeros_like(r)
        xs = np.array([p[0] for p in self.overestimate])
        ys = np.array([p[1] for p in self.overestimate])
        return np.interp(r, xs, ys)


def disdrometer_log(model: DisdrometerModel, schedule: RateSchedule, t_start_s: float, t_end_s: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Readings between ``t_start_s`` and ``t_end_s``.

    Returns:
        t_s (K,) reading times (end of each integration interval), rate_mmh (K,).
    """
    n = int(np.floor((t_end_s - t_start_s) / model.interval_s))
    t = t_start_s + model.interval_s * (np.arange(n) + 1)
    true = schedule.mean_rate(t - model.interval_s, t)
    noise = rng.standard_normal(n) * model.accuracy_rel / 2.0
    reading = np.maximum(true * (1.0 + model.bias(true)) * (1.0 + noise), 0.0)
    return t, np.round(reading, 3)


def write_disdrometer_csv(path: str | os.PathLike[str], t_s: np.ndarray, rate_mmh: np.ndarray) -> None:
    """Write ``time,rain_rate_mmh`` rows (unix seconds, mm/h) atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([TIME_COLUMN, RATE_COLUMN])
    for t, r in zip(t_s, rate_mmh):
        w.writerow([f"{t:.3f}", f"{r:.3f}"])
    atomic_write_text(path, buf.getvalue())
