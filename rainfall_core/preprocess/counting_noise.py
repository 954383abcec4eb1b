"""The disdrometer's counting noise, estimated from its particle counts (real recordings).

A simulated session knows the true rain rate and scores every model against it. A real one does
not, but an OTT Parsivel2 telegram reports how many particles it counted (field 11) in the interval
of each reading, and the rate from ``n`` drops has a relative spread of
``sqrt(E[D^6] / (n E[D^3]^2))`` (a compound Poisson sum of drop volumes,
``simulation.disdrometer.DropFlux``): the reading's counting noise. Two collocated Parsivels differ
by ~15 % at short steps (Jaffrain & Berne, J. Hydrometeor. 2011), close to what this predicts at
10 s. The size moments come from a Marshall-Palmer distribution at the reading's rate (an
assumption: the Parsivel's own spectrum, field 93, would give them exactly).

:func:`window_target_noise` carries that noise through the ground-truth chain the targets go
through (centring, Savitzky-Golay filter, trim, interpolation, the window mean) by Monte Carlo:
its result is each window's target standard deviation, the ``target_noise`` of a problem file,
whose RMS is the ``reference`` floor ``evaluate`` reports for real data.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from rainfall_core.errors import DataError

#: Monte Carlo draws of the counting noise through the ground-truth chain.
NOISE_DRAWS = 48


def telegram_particle_counts(path: Path) -> np.ndarray | None:
    """(M,) particle counts (field 11) of a Parsivel telegram log, one per telegram in file order,
    or None when the log is not a telegram log or a telegram lacks field 11."""
    from rainfall_core.io.parsivel import MAX_LINE_BYTES, looks_like_telegrams, parse_telegram

    if not looks_like_telegrams(path):
        return None
    counts: list[int] = []
    try:
        with open(path, "rb") as f:
            for n, raw in enumerate(f, start=1):
                if len(raw) > MAX_LINE_BYTES or not raw.strip().strip(b"\x02\x03").strip():
                    continue
                tg = parse_telegram(raw, where=f"{path}:{n}")
                if tg.particles is None:
                    return None
                counts.append(int(tg.particles))
    except OSError as exc:
        raise DataError(f"{path}: cannot read the telegram log: {exc.strerror or exc}") from None
    return np.asarray(counts, dtype=np.float64)


def reading_noise_sd(rate_mmh: np.ndarray, particles: np.ndarray) -> np.ndarray:
    """(M,) standard deviation (mm/h) of each reading from counting ``particles`` drops at ``rate_mmh``."""
    from rainfall_core.simulation.disdrometer import DisdrometerModel, drop_flux

    rate = np.asarray(rate_mmh, dtype=np.float64)
    n = np.asarray(particles, dtype=np.float64)
    out = np.zeros(rate.shape)
    model = DisdrometerModel()
    cache: dict[float, float] = {}
    for i, (r, k) in enumerate(zip(rate, n)):
        if not (r > 0 and k > 0):
            continue
        key = round(float(np.log(r)), 2)  # the shape factor changes slowly with the rate
        if key not in cache:
            f = drop_flux(model, float(np.exp(key)))
            cache[key] = float(np.sqrt(f.m6_mm6) / f.m3_mm3)
        out[i] = r * cache[key] / np.sqrt(k)
    return out


def window_target_noise(t_s: np.ndarray, rate_mmh: np.ndarray, sd_mmh: np.ndarray,
                        targets: Callable[[np.ndarray], np.ndarray], *, seed: int = 0,
                        draws: int = NOISE_DRAWS) -> np.ndarray:
    """(N,) standard deviation of each window's target from the readings' counting noise.

    Args:
        t_s, rate_mmh, sd_mmh: (M,) the readings (centred times), their rates and noise sd.
        targets: readings (M,) -> the windows' targets (N,): the whole ground-truth chain.
        seed, draws: Monte Carlo settings (seeded: the same recording gives the same estimate).
    """
    base = targets(rate_mmh)
    rng = np.random.default_rng(seed)
    sq = np.zeros(base.shape)
    for _ in range(draws):
        noisy = np.maximum(rate_mmh + sd_mmh * rng.standard_normal(len(rate_mmh)), 0.0)
        sq += (targets(noisy) - base) ** 2
    return np.sqrt(sq / draws)
