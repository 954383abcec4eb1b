"""Where the simulated rain points lie and how bright they are: points per frame by distance from
the sensor, per crop box, and the reported reflectivity of the rain points.

Nothing here is a calibration target: the rain echoes come from the link budget (``rain.py``,
``sensors.py``). :func:`rain_point_profile` measures on simulated frames of a parked vehicle what
the README's simulator section shows: the radial histogram, the counts per crop box and the
histogram of the integer reflectivity the sensor reports for rain.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rainfall_core.preprocess.crop import CropBox
from rainfall_core.simulation.frame import FrameSimulator, RainOptions
from rainfall_core.simulation.scene import make_scene
from rainfall_core.simulation.sensors import SensorModel
from rainfall_core.simulation.trajectory import Stationary


@dataclass(frozen=True)
class RainProfile:
    """Rain points of simulated frames at one rate.

    Attributes:
        rate_mmh: the rain rate.
        edges_m: (B+1,) edges of the horizontal-distance bins (m).
        per_frame: (B,) mean rain points per frame in each bin, inside the crop box's z range.
        box_counts: mean rain points per frame in each crop box, by box side (m).
        intensity_counts: (256,) rain points per frame in the first crop box by reported
            reflectivity byte 0..255.
        mean_range_m: mean distance from the sensor of the rain points in the first crop box.
    """

    rate_mmh: float
    edges_m: np.ndarray
    per_frame: np.ndarray
    box_counts: dict[float, float]
    intensity_counts: np.ndarray
    mean_range_m: float

    @property
    def intensity_median(self) -> float:
        c = np.cumsum(self.intensity_counts)
        return float(np.searchsorted(c, 0.5 * c[-1])) if c[-1] > 0 else float("nan")

    @property
    def intensity_mean(self) -> float:
        n = self.intensity_counts.sum()
        return float(np.dot(np.arange(256), self.intensity_counts) / n) if n > 0 else float("nan")


def rain_point_profile(sensor: SensorModel, rates_mmh: Sequence[float], *, frames: int = 10, seed: int = 0,
                       box_sizes_m: Sequence[float] = (10.0, 15.0, 20.0), bin_m: float = 0.5,
                       max_distance_m: float = 14.0, rain: RainOptions = RainOptions(),
                       scene: str = "hall") -> list[RainProfile]:
    """Profiles of ``frames`` simulated frames per rate (parked vehicle, sensor frame, the crop
    box's default z range)."""
    sim = FrameSimulator(sensor, make_scene(scene), rain=rain)
    rng = np.random.default_rng(seed)
    pose = Stationary().pose(0.0)
    edges = np.arange(0.0, max_distance_m + bin_m / 2, bin_m)
    boxes = {float(s): CropBox(size_m=float(s)) for s in box_sizes_m}
    z_box = next(iter(boxes.values()))
    out = []
    for rate in rates_mmh:
        hist = np.zeros(len(edges) - 1)
        counts = {s: 0 for s in boxes}
        inten = np.zeros(256)
        ranges: list[np.ndarray] = []
        for _ in range(frames):
            pts = sim.frame(rng, float(rate), pose).noise
            in_z = (pts["z"] >= z_box.z_min_m) & (pts["z"] <= z_box.z_max_m)
            hist += np.histogram(np.hypot(pts["x"], pts["y"])[in_z], edges)[0]
            for s, box in boxes.items():
                counts[s] += int(box.mask(pts).sum())
            first = pts[z_box.mask(pts)]
            inten += np.bincount(np.clip(first["intensity"].astype(np.int64), 0, 255), minlength=256)
            ranges.append(np.sqrt(first["x"] ** 2 + first["y"] ** 2 + first["z"] ** 2))
        r = np.concatenate(ranges) if ranges else np.zeros(0)
        out.append(RainProfile(rate_mmh=float(rate), edges_m=edges, per_frame=hist / frames,
                               box_counts={s: c / frames for s, c in counts.items()}, intensity_counts=inten / frames,
                               mean_range_m=float(r.mean()) if len(r) else float("nan")))
    return out
