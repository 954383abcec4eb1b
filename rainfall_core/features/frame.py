"""Per-frame features of the rain-noise points in the crop box (paper Sec. III-F).

Each feature maps one frame's points (a structured array with ``x y z intensity``, metres, in the
sensor frame, already cropped and noise-extracted) to one number. The paper's four are
:data:`FRAME_FEATURES`; more can be selected by name from :data:`FEATURES`.

Frames with fewer than 2 points (documented values, so that quiet frames still give numbers):

=====================  ===================  ==========================================
feature                0 points             1 point
=====================  ===================  ==========================================
count                  0                    1
intensity, median_…    0                    the point's intensity
range, height          0                    the point's value
mst, mst_* (all)       0                    0 (no tree)
std_intensity          0                    0
=====================  ===================  ==========================================
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from rainfall_core import settings as S
from rainfall_core.errors import ConfigError
from rainfall_core.features.mst import emst_length
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.preprocess.crop import CropBox

#: The paper's per-frame features, in the order of the window feature vector.
FRAME_FEATURES: tuple[str, ...] = S.FRAME_FEATURES  # the default set (one home: rainfall_core.settings)


@dataclass(frozen=True)
class FeatureSpec:
    name: str
    description: str
    unit: str
    func: Callable[[dict], float]


def _mean(a: np.ndarray) -> float:
    return float(np.mean(a, dtype=np.float64)) if len(a) else 0.0


def _ctx_mst(ctx: dict) -> float:
    if "mst_m" not in ctx:
        ctx["mst_m"] = emst_length(ctx["xyz"]) if ctx["n"] >= 2 else 0.0
    return ctx["mst_m"]


FEATURES: dict[str, FeatureSpec] = {s.name: s for s in (
    FeatureSpec("count", "number of noise points in the crop box", "points", lambda c: float(c["n"])),
    FeatureSpec("intensity", "mean intensity of the points", "sensor units", lambda c: _mean(c["intensity"])),
    FeatureSpec("range", "mean distance of the points from the sensor", "m", lambda c: _mean(c["range"])),
    FeatureSpec("mst", "EMST length / expected EMST length of as many uniform points in the box", "1",
                lambda c: c["normalizer"].normalize(_ctx_mst(c), c["n"])),
    FeatureSpec("median_intensity", "median intensity (the published code's extra feature)", "sensor units",
                lambda c: float(np.median(c["intensity"])) if c["n"] else 0.0),
    FeatureSpec("std_intensity", "standard deviation of the intensity", "sensor units",
                lambda c: float(np.std(c["intensity"], dtype=np.float64)) if c["n"] else 0.0),
    FeatureSpec("height", "mean z of the points", "m", lambda c: _mean(c["xyz"][:, 2])),
    FeatureSpec("mst_length", "EMST length, not normalized", "m", _ctx_mst),
    FeatureSpec("mst_mean_edge", "EMST length / (N - 1), the published code's normalization", "m",
                lambda c: _ctx_mst(c) / (c["n"] - 1) if c["n"] >= 2 else 0.0),
)}
if tuple(FEATURES) != S.FRAME_FEATURE_NAMES:  # the settings home lists the names the page and API accept
    raise RuntimeError(f"rainfall_core.settings.FRAME_FEATURE_NAMES {S.FRAME_FEATURE_NAMES} must be the computed "
                       f"features {tuple(FEATURES)}")


def check_feature_names(names: Sequence[str], *, where: str = "features") -> tuple[str, ...]:
    """Validate per-frame feature names (known, no repeats) and return them as a tuple."""
    names = tuple(names)
    if not names:
        raise ConfigError(f"{where}: no per-frame features selected")
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise ConfigError(f"{where}: unknown per-frame feature(s) {', '.join(unknown)} "
                          f"(known: {', '.join(FEATURES)})")
    if len(set(names)) != len(names):
        raise ConfigError(f"{where}: per-frame feature listed twice in {list(names)}")
    return names


def frame_features(points: np.ndarray, box: CropBox, normalizer: MstNormalizer | None,
                   names: Sequence[str] = FRAME_FEATURES) -> np.ndarray:
    """The per-frame features of one frame.

    Args:
        points: structured array (P,) with ``x y z`` (m, sensor frame) and ``intensity``; the
            frame's noise points inside ``box``.
        box: the crop box (only used to look up the normalizer when none is given).
        normalizer: the box's MST normalizer (pass it: looking it up per frame costs a dict access).
        names: which features, in output order.

    Returns:
        (K,) float64, one value per name.
    """
    if normalizer is None:
        normalizer = MstNormalizer.for_box(box)
    n = int(len(points))
    xyz = np.empty((n, 3), dtype=np.float64)
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = points["x"], points["y"], points["z"]
    names_in = points.dtype.names or ()
    intensity = points["intensity"] if "intensity" in names_in else np.zeros(n, np.float32)
    ctx = {"n": n, "xyz": xyz, "intensity": intensity, "normalizer": normalizer,
           "range": np.sqrt((xyz * xyz).sum(axis=1))}
    return np.array([FEATURES[name].func(ctx) for name in names], dtype=np.float64)
