"""The facility's rain rate over a session: set-point segments, transitions and fluctuation.

A session is a sequence of constant-rate segments, grouped into recordings. Each segment may
start with ``settle_s`` seconds that are not recorded (the paper lets the rate stabilize for
3 minutes before a moving recording starts). When a segment's set point differs from the one
before, the facility ramps to it over ``transition_s`` seconds (a cosine ramp from the start of
the settle time, so with no settle time the ramp is recorded at the segment's start, where the
ground-truth filter trims it away).

Real rain is not stationary, and it is not the same everywhere in the hall. The rate field is a
shared component plus a local one at the disdrometer's post:

* in the lidar's crop box: ``rate = setpoint * (1 + x(t))`` (:meth:`RateSchedule.rate`);
* at the disdrometer: ``setpoint * (1 + x(t) + y(t))`` (:meth:`RateSchedule.local_rate`),

with ``x`` a smooth, band-limited Gaussian process (squared-exponential covariance, relative
standard deviation ``fluctuation_rel``, length scale ``fluctuation_time_s``;
:func:`smooth_fluctuation`) and ``y`` an Ornstein-Uhlenbeck process (``local_fluctuation_rel``,
``local_fluctuation_time_s``), drawn on a 1 s grid and linearly interpolated. Relative, so the
fluctuation grows with the rate. ``x`` is the facility's supply: pumps and valves drift
smoothly, the whole rain area together, over tens of seconds. ``y`` is what one post may see
beyond that (0 by default: the pure randomness of sampling a 54 cm^2 beam is the disdrometer's
drop counting, see ``disdrometer``).

Why smooth: the paper gives two facts that must hold together: its filtered ground truth moves
3.5 mm/h on average between 10 s readings at 15-50 mm/h, and its model reaches 2.4-3.5 mm/h, so
the filtered trace stays within ~2.5 mm/h of the rate the lidar sees. A rough (OU) path puts
power at periods the ground-truth filter (Savitzky-Golay order 2 over 9 readings) removes from
the trace while the lidar still sees them: OU 36 % / 30 s gave the 3.5 mm/h trace change but a
6.5 mm/h floor (``groundtruth_stats``: RMS of window target minus the lidar volume's mean rate).

Calibration (``groundtruth_stats``, primary preset: 10 s readings stamped at the end of their
interval and centred by the pipeline, drop counting through 54 cm^2, +-5 % accuracy, the preset's
overestimation; 12 seeds), to the paper's two facts together: filtered trace change 3.5 +- 0.5
mm/h and a target-vs-truth floor <= 2.5 mm/h. Over the smooth process the two move together:
0.55 / 40 s -> change 3.46, floor 2.60; 0.5 / 40 s -> 3.19, 2.49; 0.5 / 50 s -> 2.57, 2.41;
0.45 / 30 s -> 3.51, 2.94. The defaults ``fluctuation_rel = 0.5``, ``fluctuation_time_s = 40``
meet both. (Before readings were centred, the 5 s lag of end-stamped readings alone added ~1 mm/h
to the floor: 3.49 at 0.55 / 40 s.) The facility holds its set points: the fluctuation is made to
average 0 over each segment (its controller regulates the mean), so each segment's mean true rate
is its label within ~10 % (clipping at 0 mm/h aside). No model result was used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Defaults, calibrated in the module docstring (both facts of the paper at once).
FLUCTUATION_REL = 0.5
FLUCTUATION_TIME_S = 40.0
LOCAL_FLUCTUATION_REL = 0.0
LOCAL_FLUCTUATION_TIME_S = 10.0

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
        fluctuation_rel: relative standard deviation of the shared fluctuation (0 disables it).
        fluctuation_time_s: its correlation time.
        local_fluctuation_rel, local_fluctuation_time_s: the same for the local component at the
            disdrometer's post (0 disables it).
        initial_rate_mmh: set point before the first segment (0: dry hall).
    """

    def __init__(self, segments: list[TimedSegment], rng: np.random.Generator, *, transition_s: float = 60.0,
                 fluctuation_rel: float = FLUCTUATION_REL, fluctuation_time_s: float = FLUCTUATION_TIME_S,
                 local_fluctuation_rel: float = LOCAL_FLUCTUATION_REL,
                 local_fluctuation_time_s: float = LOCAL_FLUCTUATION_TIME_S,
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
        # Shared component first, then the local one, from the same stream: a seed fixes both.
        fluct = smooth_fluctuation(rng, n, fluctuation_rel, fluctuation_time_s, grid_s)
        self._fluct = fluct - self._segment_offsets(fluct)
        self._local = _ornstein_uhlenbeck(rng, n, local_fluctuation_rel, local_fluctuation_time_s, grid_s)

    def _segment_offsets(self, fluct: np.ndarray) -> np.ndarray:
        """(n,) the mean of ``fluct`` over each segment's recorded span, blended over ``transition_s``
        from one segment to the next: subtracted, it makes the fluctuation average 0 over every
        segment (the facility's controller holds each set point; the supply drifts around it)."""
        g = self._grid
        offset = np.zeros(len(g))
        prev = 0.0
        for seg in self.segments:
            inside = (g >= seg.start_s) & (g <= seg.end_s)
            mean = float(fluct[inside].mean()) if inside.any() else 0.0
            ramp = max(self.transition_s, 1.0)
            w = np.clip((g - seg.settle_start_s) / ramp, 0.0, 1.0)
            value = prev + (mean - prev) * w
            offset = np.where(g >= seg.settle_start_s, value, offset)
            prev = mean
        return offset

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
        """Rain rate in the lidar's volume (mm/h, >= 0) at ``t_s``: set point and shared fluctuation."""
        t = np.asarray(t_s, dtype=float)
        x = np.interp(t, self._grid, self._fluct)
        return np.maximum(self.setpoint(t) * (1.0 + x), 0.0)

    def local_rate(self, t_s: np.ndarray | float) -> np.ndarray:
        """Rain rate at the disdrometer's post (mm/h, >= 0): shared plus local fluctuation."""
        t = np.asarray(t_s, dtype=float)
        x = np.interp(t, self._grid, self._fluct) + np.interp(t, self._grid, self._local)
        return np.maximum(self.setpoint(t) * (1.0 + x), 0.0)

    def mean_rate(self, t_start_s: np.ndarray, t_end_s: np.ndarray, *, step_s: float = 0.5,
                  local: bool = False) -> np.ndarray:
        """Mean rate over each interval ``[t_start, t_end]`` (arrays of equal shape), in the lidar's
        volume or (``local``) at the disdrometer's post."""
        t_start = np.asarray(t_start_s, dtype=float)
        t_end = np.asarray(t_end_s, dtype=float)
        if t_start.size == 0:  # e.g. no disdrometer reading in a session shorter than its interval
            return np.zeros(t_start.shape)
        k = max(int(round(float(np.max(t_end - t_start)) / step_s)), 1)
        frac = (np.arange(k) + 0.5) / k
        ts = t_start[..., None] + (t_end - t_start)[..., None] * frac
        return (self.local_rate(ts) if local else self.rate(ts)).mean(axis=-1)


def smooth_fluctuation(rng: np.random.Generator, n: int, sigma: float, length_s: float, grid_s: float) -> np.ndarray:
    """(n,) stationary Gaussian process with a squared-exponential covariance
    ``sigma^2 exp(-tau^2 / (2 length_s^2))`` on a grid of ``grid_s``; zeros (no draws) when ``sigma`` is 0.

    White noise convolved with a Gaussian kernel of standard deviation ``length_s / sqrt(2)`` has
    exactly that covariance; the kernel is normalized to unit energy so the variance is
    ``sigma^2``. The path is smooth (no power at periods much shorter than ``length_s``), as a
    facility whose pumps and valves drift.
    """
    x = np.zeros(n)
    if sigma > 0:
        s = length_s / math.sqrt(2.0) / grid_s
        half = int(math.ceil(4.0 * s))
        k = np.arange(-half, half + 1, dtype=float)
        kernel = np.exp(-0.5 * (k / max(s, 1e-9)) ** 2)
        kernel /= math.sqrt(float(np.sum(kernel ** 2)))
        from scipy.signal import fftconvolve

        x = sigma * fftconvolve(rng.standard_normal(n + 2 * half), kernel, mode="valid")
    return x


def _ornstein_uhlenbeck(rng: np.random.Generator, n: int, sigma: float, tau_s: float, grid_s: float) -> np.ndarray:
    """(n,) stationary OU process (standard deviation ``sigma``, correlation time ``tau_s``) on a
    grid of ``grid_s``; zeros (and no draws) when ``sigma`` is 0."""
    x = np.zeros(n)
    if sigma > 0:
        a = math.exp(-grid_s / tau_s)
        noise = rng.standard_normal(n) * sigma * math.sqrt(1.0 - a * a)
        x[0] = rng.standard_normal() * sigma
        # The OU recursion is a first-order IIR filter: scipy's lfilter runs it in C.
        from scipy.signal import lfilter

        x[1:] = lfilter([1.0], [1.0, -a], noise[1:], zi=[a * x[0]])[0]
    return x
