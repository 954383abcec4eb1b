"""Ground truth from the disdrometer, as in the paper (Sec. IV-B).

Per constant-rate segment (a time range of the session manifest):

1. the disdrometer measurements inside the segment are smoothed with a Savitzky-Golay filter
   (polynomial order 2, window 9 samples);
2. the first and the last 10 smoothed measurements are dropped (the rate settles after a change;
   at 0.1 Hz that is 100 s at each end);
3. the kept trace is linearly interpolated to each lidar frame time.

Frames outside every kept part are not used (``valid`` is False). A segment with at most
``2 * trim`` measurements keeps nothing.

Before filtering, each reading is centred on the interval it integrates (:func:`centre_readings`):
loggers stamp a reading at the end of its interval (a Parsivel telegram reports the interval
before it), so an uncentred 10 s reading lags the rain the lidar sees by 5 s, which alone added
about 1 mm/h to the simulated ground-truth floor. The manifest says how its log is stamped
(``[disdrometer] stamp = "end" | "start" | "mid"``, default ``end``; ``interval_s``, default the
median spacing of the readings).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import DataError
from rainfall_core.io.session import Segment
from rainfall_core.settings import DEFAULT_DISDROMETER_STAMP, DISDROMETER_STAMPS

SG_WINDOW = 9
SG_ORDER = 2
TRIM = 10
#: How a disdrometer log stamps its readings, and the default (as loggers do): the settings' home.
STAMPS = DISDROMETER_STAMPS
DEFAULT_STAMP = DEFAULT_DISDROMETER_STAMP


def centre_readings(t_s: np.ndarray, stamp: str, interval_s: float | None = None) -> np.ndarray:
    """Reading times moved to the middle of the interval each reading integrates.

    Args:
        t_s: (M,) reading times (unix s) as logged.
        stamp: ``end`` (stamped when the interval closes), ``start`` or ``mid`` (already centred).
        interval_s: the integration interval (s); None: the median spacing of the readings.
    Returns:
        (M,) centred times (a copy).
    """
    t = np.array(t_s, dtype=np.float64)
    if stamp not in STAMPS:
        raise ValueError(f"unknown stamp convention {stamp!r} (known: {', '.join(STAMPS)})")
    if stamp == "mid" or len(t) == 0:
        return t
    if interval_s is None:
        if len(t) < 2:
            return t
        interval_s = float(np.median(np.diff(t)))
    return t - 0.5 * interval_s if stamp == "end" else t + 0.5 * interval_s


@dataclass(frozen=True, eq=False)
class KeptPiece:
    """The kept, filtered measurements of one segment."""

    segment: Segment
    t_s: np.ndarray      # (M,) measurement times
    rate_mmh: np.ndarray  # (M,) filtered rate

    @property
    def start_s(self) -> float:
        return float(self.t_s[0])

    @property
    def end_s(self) -> float:
        return float(self.t_s[-1])


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Filtered, trimmed disdrometer trace per segment."""

    pieces: tuple[KeptPiece, ...]

    def at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rate_mmh (F,), valid (F,) bool)`` at ``times_s``; rate is 0 where not valid."""
        t = np.asarray(times_s, dtype=np.float64)
        rate = np.zeros(t.shape)
        valid = np.zeros(t.shape, bool)
        for piece in self.pieces:
            inside = (t >= piece.start_s) & (t <= piece.end_s)
            if np.any(inside):
                rate[inside] = np.interp(t[inside], piece.t_s, piece.rate_mmh)
                valid |= inside
        return rate, valid

    def segment_index(self, times_s: np.ndarray) -> np.ndarray:
        """(F,) int: index into ``pieces`` of the piece covering each time, -1 if none."""
        t = np.asarray(times_s, dtype=np.float64)
        out = np.full(t.shape, -1, dtype=np.int64)
        for k, piece in enumerate(self.pieces):
            out[(t >= piece.start_s) & (t <= piece.end_s)] = k
        return out

    @property
    def kept_ranges_s(self) -> list[tuple[float, float]]:
        return [(p.start_s, p.end_s) for p in self.pieces]


def _savgol():
    # Imported on first use: scipy.signal takes ~0.6 s to import, which every feature worker
    # process (none of which filters ground truth) would otherwise pay at start.
    from scipy.signal import savgol_filter

    return savgol_filter


def filter_ground_truth(t_s: np.ndarray, rate_mmh: np.ndarray, segments: Sequence[Segment], *,
                        window: int = SG_WINDOW, order: int = SG_ORDER, trim: int = TRIM,
                        where: str = "disdrometer") -> GroundTruth:
    """Savitzky-Golay filter, trim and keep the disdrometer trace of each segment.

    Args:
        t_s: (M,) strictly increasing measurement times (unix s).
        rate_mmh: (M,) measured rate.
        segments: constant-rate segments (only their time ranges are used).
        window, order, trim: filter window (samples, odd), polynomial order, samples dropped at
            each end of a segment.
        where: how to name the source in errors.

    Raises:
        DataError: unsorted input, or no segment keeps any measurement.
    """
    t = np.asarray(t_s, dtype=np.float64)
    r = np.asarray(rate_mmh, dtype=np.float64)
    if t.shape != r.shape or t.ndim != 1:
        raise DataError(f"{where}: times {t.shape} and rates {r.shape} differ in shape")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise DataError(f"{where}: measurement times must increase strictly")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(r))):
        raise DataError(f"{where}: non-finite measurement")
    pieces = []
    counts = []
    for seg in sorted(segments, key=lambda s: s.start_s):
        inside = (t >= seg.start_s) & (t <= seg.end_s)
        n = int(inside.sum())
        counts.append(n)
        if n <= 2 * trim or n < window:
            continue
        smooth = _savgol()(r[inside], window_length=window, polyorder=order, mode="interp")
        pieces.append(KeptPiece(segment=seg, t_s=t[inside][trim:n - trim],
                                rate_mmh=np.maximum(smooth[trim:n - trim], 0.0)))
    if not pieces:
        if len(t):
            span = f"measurements cover {t[0]:.1f}..{t[-1]:.1f} s"
        else:
            span = "no measurements"
        segs = ", ".join(f"{s.name or s.recording} {s.start_s:.1f}..{s.end_s:.1f} s ({c} measurements)"
                         for s, c in zip(sorted(segments, key=lambda s: s.start_s), counts))
        raise DataError(f"{where}: no ground truth left: every segment needs more than {2 * trim} "
                        f"measurements inside it ({span}; segments: {segs or 'none'})")
    return GroundTruth(pieces=tuple(pieces))
