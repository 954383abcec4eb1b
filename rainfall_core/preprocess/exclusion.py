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

import numpy as np

from rainfall_core.errors import ConfigError


@dataclass(frozen=True)
class ExclusionBox:
    """Axis-aligned box in the sensor frame (m): ``lower`` (x, y, z) to ``upper`` (x, y, z)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    @classmethod
    def from_list(cls, values: Sequence[float], where: str) -> ExclusionBox:
        """From ``[x_min, y_min, z_min, x_max, y_max, z_max]``; ConfigError naming ``where``."""
        v = [float(x) for x in values]
        if len(v) != 6 or not all(np.isfinite(v)):
            raise ConfigError(f"{where}: an exclusion box is [x_min, y_min, z_min, x_max, y_max, z_max] (6 finite "
                              f"numbers, m), got {list(values)}")
        lo, hi = tuple(v[:3]), tuple(v[3:])
        if not all(a < b for a, b in zip(lo, hi)):
            raise ConfigError(f"{where}: exclusion box {v}: each minimum must be below its maximum")
        return cls(lower=lo, upper=hi)  # type: ignore[arg-type]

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


def parse_gate(exclude_boxes: Sequence[Sequence[float]], intensity_min: float | None, intensity_max: float | None,
               where: str) -> PointGate:
    """A :class:`PointGate` from the ``[features]`` keys (ConfigError naming ``where`` and the key)."""
    if not isinstance(exclude_boxes, (list, tuple)):
        raise ConfigError(f"{where}: 'exclude_boxes' must be an array of [x_min, y_min, z_min, x_max, y_max, z_max]")
    boxes = []
    for i, b in enumerate(exclude_boxes):
        numbers = isinstance(b, (list, tuple)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in b)
        if not numbers:
            raise ConfigError(f"{where}: exclude_boxes[{i}] must be 6 numbers [x_min, y_min, z_min, x_max, y_max, "
                              f"z_max], got {b!r}")
        boxes.append(ExclusionBox.from_list(b, f"{where} exclude_boxes[{i}]"))
    if (intensity_min is None) != (intensity_max is None):
        lo = -np.inf if intensity_min is None else float(intensity_min)
        hi = np.inf if intensity_max is None else float(intensity_max)
        rng: tuple[float, float] | None = (lo, hi)
    elif intensity_min is None:
        rng = None
    else:
        rng = (float(intensity_min), float(intensity_max))  # type: ignore[arg-type]
    if rng is not None and not rng[0] <= rng[1]:
        raise ConfigError(f"{where}: intensity_min ({rng[0]}) must not be above intensity_max ({rng[1]})")
    return PointGate(exclusions=tuple(boxes), intensity_range=rng)
