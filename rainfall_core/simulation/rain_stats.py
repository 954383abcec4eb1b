"""Where the simulated rain points lie: points per frame by distance from the sensor and per crop box.

The simulator's rain physics is calibrated to data facts of the paper's hall (``rain.py``): a few
hundred rain points per frame in the 10 m box at 15 mm/h and ~2000 at 50 mm/h, and at 50 mm/h the
20 m box holds >= 1.5x and the 15 m box >= 1.2x the 10 m box's points. :func:`rain_point_profile`
measures those figures on simulated frames of a parked vehicle, and the radial histogram behind
the README's plot.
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
    """

    rate_mmh: float
    edges_m: np.ndarray
    per_frame: np.ndarray
    box_counts: dict[float, float]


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
        for _ in range(frames):
            pts = sim.frame(rng, float(rate), pose).noise
            in_z = (pts["z"] >= z_box.z_min_m) & (pts["z"] <= z_box.z_max_m)
            hist += np.histogram(np.hypot(pts["x"], pts["y"])[in_z], edges)[0]
            for s, box in boxes.items():
                counts[s] += int(box.mask(pts).sum())
        out.append(RainProfile(rate_mmh=float(rate), edges_m=edges, per_frame=hist / frames,
                               box_counts={s: c / frames for s, c in counts.items()}))
    return out
