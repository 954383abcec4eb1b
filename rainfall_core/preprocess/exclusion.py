"""The point gate applied after the crop box: exclusion boxes and an intensity range.

A sensor on a car sees its own body (mirrors, bonnet, roof rack) inside any crop box, and a
sensor's weak echoes may sit in a known intensity band: the paper authors' own configurations
remove an inner vehicle box and keep intensities 0..20 for one sensor. :class:`PointGate` holds
both and removes, from the cropped noise points of a frame, every point inside one of the
exclusion boxes (closed boxes, sensor frame, m) and every point whose intensity lies outside
``intensity_range`` (closed; None keeps all).

In a session manifest or dataset config the gate is part of ``[features]``::

    exclude_boxes = [[-2.4, -1.0, -2.0, 2.4, 1.0, 0.1]]   # [x_min, y_min, z_min, x_max, y_max, z_max], m
    intensity_min = 0.0
    intensity_max = 20.0
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rainfall_core import settings as S
from rainfall_core.errors import ConfigError


@dataclass(frozen=True)
class ExclusionBox:
    """Axis-aligned box in the sensor frame (m): ``lower`` (x, y, z) to ``upper`` (x, y, z)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    @classmethod
    def from_list(cls, values: Sequence[float], where: str = "exclusion box") -> ExclusionBox:
        """From ``[x_min, y_min, z_min, x_max, y_max, z_max]``, checked by the settings home's rule
        (:func:`rainfall_core.settings.check_exclude_boxes`); ConfigError naming ``where``."""
        (v,) = S.check_exclude_boxes([values], where)
        return cls(lower=(v[0], v[1], v[2]), upper=(v[3], v[4], v[5]))

    def as_list(self) -> list[float]:
        return [*map(float, self.lower), *map(float, self.upper)]

    def contains(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the closed box."""
        (x0, y0, z0), (x1, y1, z1) = self.lower, self.upper
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


@dataclass(frozen=True)
class PointGate:
    """Exclusion boxes and an intensity range (closed, or None: every intensity)."""

    exclusions: tuple[ExclusionBox, ...] = ()
    intensity_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.intensity_range is not None:
            lo, hi = self.intensity_range
            if np.isnan(lo) or np.isnan(hi) or lo > hi:
                raise ConfigError(f"intensity range: intensity_min ({lo}) must not be above intensity_max ({hi})")

    @property
    def active(self) -> bool:
        return bool(self.exclusions) or self.intensity_range is not None

    @property
    def key(self) -> dict:
        """What the gate changes, for cache keys (empty for the gate that keeps everything)."""
        if not self.active:
            return {}
        return {"exclude": [b.as_list() for b in self.exclusions],
                "intensity": None if self.intensity_range is None else [float(v) for v in self.intensity_range]}

    def keep(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the points the gate keeps (structured array with x, y, z and, for the
        intensity range, ``intensity``; a cloud without intensity counts as intensity 0)."""
        n = len(points)
        keep = np.ones(n, bool)
        if not self.active or n == 0:
            return keep
        x, y, z = points["x"], points["y"], points["z"]
        for box in self.exclusions:
            keep &= ~box.contains(x, y, z)
        if self.intensity_range is not None:
            lo, hi = self.intensity_range
            names = points.dtype.names or ()
            v = points["intensity"] if "intensity" in names else np.zeros(n, np.float32)
            keep &= (v >= lo) & (v <= hi)
        return keep

    def apply(self, points: np.ndarray) -> np.ndarray:
        """The points the gate keeps (the same array when it keeps everything)."""
        if not self.active or len(points) == 0:
            return points
        return points[self.keep(points)]


def parse_gate(exclude_boxes: Any, intensity_min: Any, intensity_max: Any, where: str) -> PointGate:
    """A :class:`PointGate` from the ``[features]`` keys of a manifest, a dataset config or a
    request, each checked by the settings home's rules (:func:`rainfall_core.settings.check_exclude_boxes`:
    6 numbers within +-100 m, at most 16 boxes; :func:`~rainfall_core.settings.check_intensity_range`:
    0..255); ConfigError naming ``where`` and the key. One bound alone keeps everything beyond it."""
    boxes = S.check_exclude_boxes(exclude_boxes, where)
    lo, hi = S.check_intensity_range(intensity_min, intensity_max, where)
    rng = None if lo is None and hi is None else (-np.inf if lo is None else lo, np.inf if hi is None else hi)
    return PointGate(exclusions=tuple(ExclusionBox(lower=(b[0], b[1], b[2]), upper=(b[3], b[4], b[5])) for b in boxes),
                     intensity_range=rng)
