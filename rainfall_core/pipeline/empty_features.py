"""The all-zero-features warning: no featurized frame kept a noise point, and which stage removed them.

Every window feature is then 0 and no model can tell the rain rates apart. The warning names the
stage that left no point (the recording's clouds, the crop box, the noise extraction, the
exclusion boxes or the intensity range) and the settings to change, found by running the stages
of :func:`~rainfall_core.pipeline.featurize.featurize_chunk` one by one on a few frames.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.io.bags import read_cloud_at
from rainfall_core.pipeline.frame_reader import frame_times_ns
from rainfall_core.pipeline.noise_extraction import mode_extractor
from rainfall_core.pipeline.sources import source_topic
from rainfall_core.preprocess.exclusion import PointGate

#: Frames read (evenly over the first recording) to find the stage that removed every point.
EMPTY_PROBE_FRAMES = 12
#: The head of the all-zero-features warning (the page labels the warning by it).
ALL_ZERO_FEATURES = "all-zero features"


def empty_features_warning(cfg: DatasetConfig, n_points: dict[str, np.ndarray]) -> str | None:
    """A one-line warning when no featurized frame kept a noise point (every window feature is
    then 0 and no model can tell the rain rates apart), naming the stage that removed them all:
    the crop box, the noise extraction, the exclusion boxes or the intensity range; else None.

    Args:
        n_points: recording -> (F,) noise points of each featurized frame (``FrameTable.n_points``).
    """
    frames = sum(len(v) for v in n_points.values())
    if frames == 0 or any(int(np.sum(v)) > 0 for v in n_points.values()):
        return None
    stage, key = _stage_removing_every_point(cfg, next(iter(n_points)))
    return (f"{ALL_ZERO_FEATURES}: {stage} removes every point of the {frames} frames of "
            f"{', '.join(n_points)} (every window feature is 0: a model cannot tell the rain rates apart); "
            f"change {key}")


def _stage_removing_every_point(cfg: DatasetConfig, recording: str) -> tuple[str, str]:
    """(the stage, its settings keys) that leaves no point in a few frames of ``recording``: each
    stage of :func:`~rainfall_core.pipeline.featurize.featurize_chunk` in turn on the same
    frames, read uncropped."""
    session = cfg.session
    rec = session.recording(recording)
    topic = source_topic(session, cfg.noise)
    times = frame_times_ns(session, rec, cfg)
    picks = np.unique(np.linspace(0, len(times) - 1, min(EMPTY_PROBE_FRAMES, len(times))).astype(int))
    frames = [read_cloud_at(rec.bag, topic, int(times[i]), label_field=cfg.noise.label_field) for i in picks]
    box = cfg.box
    if not any(len(f.points) for f in frames):
        return f"the recording's topic {topic} (its clouds hold no points)", "the recordings or topics"
    cropped = [replace(f, points=f.points[box.mask(f.points)]) for f in frames]
    if not any(len(f.points) for f in cropped):
        return (f"the crop box ({box.size_m:g} m, z {box.z_min_m:g}..{box.z_max_m:g} m)",
                "crop_size_m, z_min_m or z_max_m")
    extract = mode_extractor(session, rec, cfg, progress=False)
    noise = [extract(f) for f in cropped]
    if not any(len(p) for p in noise):
        return f"the noise extraction (noise = {cfg.noise.mode})", "noise"
    boxes = PointGate(exclusions=cfg.gate.exclusions)
    unboxed = [boxes.apply(p) for p in noise]
    if not any(len(p) for p in unboxed):
        return f"the exclusion boxes ({len(cfg.gate.exclusions)}, exclude_boxes)", "exclude_boxes"
    if cfg.gate.intensity_range is not None:
        lo, hi = cfg.gate.intensity_range
        return (f"the intensity range {lo:g}..{hi:g} (intensity_min, intensity_max)",
                "intensity_min or intensity_max")
    return "the crop box and the point gate", "the crop box or the point gate"
