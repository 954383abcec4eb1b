"""The facility's rain rate over a session: set-point segments, transitions and fluctuation.

A session is a sequence of constant-rate segments, grouped into recordings. Each segment may
start with ``settle_s`` seconds that are not recorded (the paper lets the rate stabilize for
3 minutes before a moving recording starts). When a segment's set point differs from the one
before, the facility ramps to it over ``transition_s`` seconds (a cosine ramp from the start of
the settle time, so with no settle time the ramp is recorded at the segment's start, where the
ground-truth filter trims it away).

Real rain is not stationary: the experienced rate is ``setpoint * (1 + x(t))`` with ``x`` an
Ornstein-Uhlenbeck process (relative standard deviation ``fluctuation_rel``, correlation time
``fluctuation_time_s``), drawn on a 1 s grid and linearly interpolated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TimedSegment:
    """One constant-rate segment on the session clock (unix seconds).

    ``settle_start_s <= start_s < end_s``; frames are recorded in ``[start_s, end_s)``.
    """

    recording: str
    name: str
    rate_mmh: float
    settle_start_s: float
    start_s: float
    end_s: float


class RateSchedule:
    """The true (experienced) rain rate of a session.

    Args:
        segments: time-ordered, non-overlapping segments.
        rng: generator for the fluctuation.
        transition_s: ramp duration between set points.
        fluctuation_rel: relative standard deviation of the fluctuation (0 disables it).
        fluctuation_time_s: its correlation time.
        initial_rate_mmh: set point before the first segment (0: dry hall).
    """

    def __init__(self, segments: list[TimedSegment], rng: np.random.Generator, *, transition_s: float = 60.0,
                 fluctuation_rel: float = 0.04, fluctuation_time_s: float = 30.0,
                 initial_rate_mmh: float = 0.0, grid_s: float = 1.0) -> None:
        if not segments:
            raise ValueError("a schedule needs at least one segment")
        self.segments = tuple(segments)
        self.transition_s = float(transition_s)
        self.initial_rate_mmh = float(initial_rate_mmh)
        self.t0 = segments[0].settle_start_s - 30.0
        self.t1 = segments[-1].end_s + 30.0
        n = int(math.ceil((self.t1 - self.t0) / grid_s)) + 1
        self._grid = self.t0 + grid_s * np.arange(n)
        x = np.zeros(n)
        if fluctuation_rel > 0:
            a = math.exp(-grid_s / fluctuation_time_s)
            noise = rng.standard_normal(n) * fluctuation_rel * math.sqrt(1.0 - a * a)
            x[0] = rng.standard_normal() * fluctuation_rel
            # The OU recursion is a first-order IIR filter: scipy's lfilter runs it in C.
            from scipy.signal import lfilter

            x[1:] = lfilter([1.0], [1.0, -a], noise[1:], zi=[a * x[0]])[0]
        self._fluct = x

    def setpoint(self, t_s: np.ndarray | float) -> np.ndarray:
        """Set point (mm/h) at ``t_s`` (unix seconds, any shape)."""
        t = np.asarray(t_s, dtype=float)
        out = np.full(t.shape, self.initial_rate_mmh)
        prev = self.initial_rate_mmh
        for seg in self.segments:
            ramp_start = seg.settle_start_s
            if self.transition_s > 0 and seg.rate_mmh != prev:
                w = np.clip((t - ramp_start) / self.transition_s, 0.0, 1.0)
                w = 0.5 - 0.5 * np.cos(np.pi * w)
                value = prev + (seg.rate_mmh - prev) * w
            else:
                value = np.full(t.shape, seg.rate_mmh)
            out = np.where(t >= ramp_start, value, out)
            prev = seg.rate_mmh
        return out

    def rate(self, t_s: np.ndarray | float) -> np.ndarray:
        """Experienced rain rate (mm/h, >= 0) at ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        x = np.interp(t, self._grid, self._fluct)
        return np.maximum(self.setpoint(t) * (1.0 + x), 0.0)

    def mean_rate(self, t_start_s: np.ndarray, t_end_s: np.ndarray, *, step_s: float = 0.5) -> np.ndarray:
        """Mean rate over each interval ``[t_start, t_end]`` (arrays of equal shape)."""
        t_start = np.asarray(t_start_s, dtype=float)
        t_end = np.asarray(t_end_s, dtype=float)
        k = max(int(round(float(np.max(t_end - t_start)) / step_s)), 1)
        frac = (np.arange(k) + 0.5) / k
        ts = t_start[..., None] + (t_end - t_start)[..., None] * frac
        return self.rate(ts).mean(axis=-1)
