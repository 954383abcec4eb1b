"""Rain-noise extraction: which points of a cropped frame are rain.

The paper removes static structure with a map and dynamic objects with semantic segmentation.
Four modes are offered; each has limits, documented here and in the README:

``none``
    The topic already holds only noise points (e.g. the output of a compare-map filter, or the
    simulator's ``/lidar/rain_noise``). Nothing is removed. Limit: whatever else the topic holds
    is counted as rain.
``label``
    The cloud carries a per-point class field (``label`` by default); points whose class is in
    ``rain_labels`` are kept. Limit: only as good as the labels (a segmentation network's
    mistakes become feature noise); the field must exist in every frame.
``background``
    Stationary platform. Space in the crop box is cut into voxels; a voxel occupied in more than
    ``static_fraction`` of the frames is static structure and every point in it is removed.
    Needs a first pass over the recording to count occupancy. Limits: the platform must not move
    (refused for recordings marked ``moving``); rain falling through a static voxel is removed
    too, and close to the sensor, where drop echoes are densest, a voxel can be occupied by rain in
    most frames at high rates (on the simulator's VLS-128 session, 0.1 m voxels and a fraction of
    0.5 lose ~10 % of the rain points and keep ~1 % as many static points; 0.2 m voxels lose over
    half): use small voxels; an object that stands still for less than ``static_fraction`` of the
    recording (a person, a parked car that leaves) is counted as rain.
``map``
    Moving platform. A static map cloud (``map`` in the manifest: ``.npy`` (P, 3) or structured
    with x/y/z, or a text file of x y z columns) and the sensor pose per frame (the odometry topic,
    interpolated to the frame time; the identity for a stationary recording without odometry);
    points closer than ``map_distance_m`` to a map point are removed. Limits: the cloud must be
    in the odometry's child frame (no extrinsic calibration is applied); localization error
    larger than ``map_distance_m`` leaves static points in; moving objects that are not in the
    map (other vehicles, people) are counted as rain: the paper's semantic segmentation step is
    not part of this mode.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from rainfall_core import settings as S
from rainfall_core.arrayfile import read_npy
from rainfall_core.errors import DataError
from rainfall_core.io.poses import PoseTrack, transform_points
from rainfall_core.preprocess.crop import CropBox

NOISE_MODES = S.NOISE_MODES


@dataclass(frozen=True)
class NoiseSettings:
    """Options of the noise extraction (see the module docstring for the modes)."""

    mode: str = S.NOISE.default
    rain_labels: tuple[int, ...] = S.RAIN_LABELS
    label_field: str = S.LABEL_FIELD
    voxel_m: float = S.VOXEL_M.default
    static_fraction: float = S.STATIC_FRACTION.default
    map_distance_m: float = S.MAP_DISTANCE_M.default

    def __post_init__(self) -> None:
        S.NOISE.check(self.mode, "noise")
        S.VOXEL_M.check(self.voxel_m, "noise")
        S.STATIC_FRACTION.check(self.static_fraction, "noise")
        S.MAP_DISTANCE_M.check(self.map_distance_m, "noise")

    @property
    def key(self) -> str:
        """Text naming everything that changes the result (for cache keys)."""
        if self.mode == "label":
            return f"label-{self.label_field}-{'.'.join(map(str, self.rain_labels))}"
        if self.mode == "background":
            return f"background-v{self.voxel_m:g}-f{self.static_fraction:g}"
        if self.mode == "map":
            return f"map-d{self.map_distance_m:g}"
        return "none"


def extract_label(points: np.ndarray, rain_labels: tuple[int, ...], *, where: str = "cloud") -> np.ndarray:
    """Points whose ``label`` is one of ``rain_labels``."""
    if "label" not in (points.dtype.names or ()):
        raise DataError(f"{where}: noise mode 'label' needs a per-point label field; the cloud has "
                        f"{', '.join(points.dtype.names or ())}")
    return points[np.isin(points["label"], np.asarray(rain_labels))]


class VoxelGrid:
    """Integer voxel indices of points in a crop box (flattened, -1 outside)."""

    def __init__(self, box: CropBox, voxel_m: float) -> None:
        self.box = box
        self.voxel_m = float(voxel_m)
        S.check_voxel_grid(box.extent_m, self.voxel_m, "noise = background")
        self.shape = tuple(int(np.ceil(e / voxel_m - 1e-9)) for e in box.extent_m)
        self.size = int(np.prod(self.shape))

    def index(self, points: np.ndarray) -> np.ndarray:
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
        ijk = np.floor((xyz - self.box.lower) / self.voxel_m).astype(np.int64)
        shape = np.asarray(self.shape)
        ijk = np.clip(ijk, 0, shape - 1)  # points on the upper faces belong to the last voxel
        return np.ravel_multi_index(ijk.T, self.shape) if len(ijk) else np.zeros(0, np.int64)


class BackgroundModel:
    """Occupancy of a stationary scene: voxels occupied in more than a fraction of frames are static.

    Feed every cropped frame to :meth:`add`, then :meth:`finish`; :meth:`remove` drops the points
    in static voxels.

    ``lost`` and ``loss_notes``: the messages of a damaged bag the occupancy pass could not read
    (only under ``allow_partial``; the model is then built from the ``frames`` that could be),
    set by whoever feeds it.
    """

    def __init__(self, box: CropBox, voxel_m: float, static_fraction: float) -> None:
        self.grid = VoxelGrid(box, voxel_m)
        self.static_fraction = float(static_fraction)
        self.counts = np.zeros(self.grid.size, dtype=np.int32)
        self.frames = 0
        self.static: np.ndarray | None = None
        self.lost = 0
        self.loss_notes: tuple[str, ...] = ()

    def add(self, points: np.ndarray) -> None:
        idx = np.unique(self.grid.index(points))  # each voxel counts once per frame
        self.counts[idx] += 1
        self.frames += 1

    def finish(self) -> BackgroundModel:
        self.static = self.counts > self.static_fraction * max(self.frames, 1)
        return self

    @classmethod
    def from_static(cls, box: CropBox, voxel_m: float, static_fraction: float, static: np.ndarray,
                    frames: int, lost: int = 0, loss_notes: tuple[str, ...] = ()) -> BackgroundModel:
        model = cls(box, voxel_m, static_fraction)
        model.static = np.asarray(static, bool)
        model.frames = frames
        model.lost, model.loss_notes = int(lost), tuple(loss_notes)
        return model

    def remove(self, points: np.ndarray) -> np.ndarray:
        if self.static is None:
            raise RuntimeError("BackgroundModel.finish() was not called")
        return points[~self.static[self.grid.index(points)]]


def load_map_cloud(path: str | os.PathLike[str]) -> np.ndarray:
    """(P, 3) float64 map points from ``.npy`` ((P, 3) or structured x/y/z) or a text file (x y z ...)."""
    p = Path(path)
    try:
        if p.suffix == ".npy":
            arr = read_npy(p, fail="not a readable map cloud", allow_structured=True)
            if arr.dtype.names is None and arr.dtype.kind not in "iuf":
                raise DataError(f"{p}: map cloud has dtype {arr.dtype}, expected numbers")
            if arr.dtype.names:
                missing = [c for c in "xyz" if c not in arr.dtype.names]
                if missing:
                    raise DataError(f"{p}: map cloud has no {'/'.join(missing)} field")
                arr = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
        else:
            text = p.read_text(encoding="utf-8")
            rows = [ln.replace(",", " ").split() for ln in text.splitlines()
                    if ln.strip() and not ln.lstrip().startswith(("#", "x", "X"))]
            arr = np.array([[float(v) for v in r[:3]] for r in rows]) if rows else np.zeros((0, 3))
    except DataError:
        raise
    except (OSError, ValueError) as exc:
        raise DataError(f"{p}: cannot read map cloud ({exc})") from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataError(f"{p}: map cloud must be (P, 3), got shape {arr.shape}")
    arr = arr[:, :3]
    if len(arr) == 0:
        raise DataError(f"{p}: map cloud is empty")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{p}: map cloud has non-finite coordinates")
    return arr


class MapFilter:
    """Removes points within ``distance_m`` of a static map, given the sensor pose of each frame."""

    def __init__(self, map_xyz: np.ndarray, distance_m: float, poses: PoseTrack) -> None:
        self.tree = cKDTree(np.asarray(map_xyz, dtype=np.float64))
        self.distance_m = float(distance_m)
        self.poses = poses

    def remove(self, points: np.ndarray, t_s: float) -> np.ndarray:
        if len(points) == 0:
            return points
        rot, trans = self.poses.at(t_s)
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1)
        world = transform_points(xyz, rot, trans)
        d, _ = self.tree.query(world, k=1, distance_upper_bound=self.distance_m)
        return points[~(d < self.distance_m)]
