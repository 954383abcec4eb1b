"""The crop box: a square in x/y centred on the sensor and a z range, in the sensor frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core import settings as S
from rainfall_core.errors import ConfigError


@dataclass(frozen=True)
class CropBox:
    """Axis-aligned box in the sensor frame (metres).

    x and y span ``[-size_m/2, +size_m/2]``, z spans ``[z_min_m, z_max_m]``. The box is closed:
    a point exactly on a face is inside. The paper uses sides of 10, 15 and 20 m; the default
    height (z from -1 to 4 m) is that of the published implementation.
    """

    size_m: float = S.CROP_SIZE_M.default
    z_min_m: float = S.Z_MIN_M.default
    z_max_m: float = S.Z_MAX_M.default

    def __post_init__(self) -> None:
        S.CROP_SIZE_M.check(self.size_m, "crop box")
        if not (np.isfinite(self.z_min_m) and np.isfinite(self.z_max_m) and self.z_max_m > self.z_min_m):
            raise ConfigError(f"crop box: z_max_m ({self.z_max_m}) must be above z_min_m ({self.z_min_m})")

    @property
    def half_m(self) -> float:
        return self.size_m / 2.0

    @property
    def lower(self) -> np.ndarray:
        """(3,) minimum corner."""
        return np.array([-self.half_m, -self.half_m, self.z_min_m])

    @property
    def upper(self) -> np.ndarray:
        """(3,) maximum corner."""
        return np.array([self.half_m, self.half_m, self.z_max_m])

    @property
    def extent_m(self) -> np.ndarray:
        """(3,) side lengths."""
        return self.upper - self.lower

    @property
    def volume_m3(self) -> float:
        return float(np.prod(self.extent_m))

    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """``((xmin, ymin, zmin), (xmax, ymax, zmax))`` as taken by ``decode_pointcloud2``."""
        return tuple(float(v) for v in self.lower), tuple(float(v) for v in self.upper)  # type: ignore[return-value]

    @property
    def key(self) -> str:
        """A stable text key for cache file names."""
        return f"s{self.size_m:g}_z{self.z_min_m:g}_{self.z_max_m:g}"

    def mask(self, points: np.ndarray) -> np.ndarray:
        """(P,) bool: which points (structured array with x y z, or (P, 3)) lie in the box."""
        x, y, z = _xyz(points)
        h = self.half_m
        return (x >= -h) & (x <= h) & (y >= -h) & (y <= h) & (z >= self.z_min_m) & (z <= self.z_max_m)


def _xyz(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if points.dtype.names:
        return points["x"], points["y"], points["z"]
    return points[:, 0], points[:, 1], points[:, 2]


def crop(points: np.ndarray, box: CropBox) -> np.ndarray:
    """The points inside ``box`` (same dtype, order kept)."""
    return points[box.mask(points)]
