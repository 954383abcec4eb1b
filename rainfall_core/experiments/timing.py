"""Timing of the experiments (the paper's timing table): per-frame features, inference, and the
whole session's features. Measurements only: nothing here is asserted on (the machine is shared).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from rainfall_core.settings import DatasetSettings

__all__ = ["frame_feature_timing", "inference_timing", "session_feature_timing"]


def frame_feature_timing(crop_size_m: float, n_points: tuple[int, ...], *, repeats: int,
                         rng: np.random.Generator) -> list[dict[str, float]]:
    """Seconds per frame for the per-frame features at ``n_points`` points (uniform in the box).

    Uniform points are used because the MST dominates and its cost depends on the number of
    points, not on where they are; the paper quotes 524 (moderate) and 2093 (dense) points.
    """
    from rainfall_core.features import FRAME_FEATURES, MstNormalizer, frame_features
    from rainfall_core.preprocess import CropBox

    box = CropBox(size_m=crop_size_m)
    normalizer = MstNormalizer.for_box(box)
    out = []
    for n in n_points:
        pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
        half = crop_size_m / 2
        pts["x"] = rng.uniform(-half, half, n)
        pts["y"] = rng.uniform(-half, half, n)
        pts["z"] = rng.uniform(box.z_min_m, box.z_max_m, n)
        pts["intensity"] = rng.uniform(0, 10, n)
        frame_features(pts, box, normalizer, FRAME_FEATURES)  # warm-up (imports, first table use)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            frame_features(pts, box, normalizer, FRAME_FEATURES)
            times.append(time.perf_counter() - t0)
        out.append({"points": int(n), "seconds_median": float(np.median(times)), "seconds_min": float(min(times)),
                    "repeats": int(repeats)})
    return out


def inference_timing(model, X: np.ndarray, *, max_samples: int = 200) -> dict[str, float]:
    """Seconds per sample, one sample at a time (as a live system would) and in one batch."""
    X = X[:max_samples]
    if len(X) == 0:
        return {}
    model.predict(X[:1])
    t0 = time.perf_counter()
    for i in range(len(X)):
        model.predict(X[i:i + 1])
    single = (time.perf_counter() - t0) / len(X)
    t0 = time.perf_counter()
    model.predict(X)
    batch = (time.perf_counter() - t0) / len(X)
    return {"seconds_per_sample_single": single, "seconds_per_sample_batch": batch, "samples": int(len(X))}



def session_feature_timing(frame_timing: list[dict[str, Any]], params: DatasetSettings) -> dict[str, Any]:
    """Feature time of the whole session at ``params``' crop box: the sum over its recordings of
    the time to compute (or load) their frame tables, run one recording per core."""
    jobs = [j for j in frame_timing
            if math.isclose(j["crop_size_m"], params.crop_size_m) and j["noise"] == params.noise]
    frames = sum(j["frames"] for j in jobs)
    seconds = sum(j["seconds"] for j in jobs)
    per_frame = seconds / frames if frames else None
    cached = bool(jobs) and all(j["cached"] for j in jobs)  # reported by the pipeline, not guessed from speed
    return {"seconds": seconds, "frames": frames, "seconds_per_frame": per_frame,
            "crop_size_m": params.crop_size_m, "recordings": [j["recording"] for j in jobs], "cached": cached,
            "mean_points": (sum(j["mean_points"] * j["frames"] for j in jobs) / frames) if frames else None}
