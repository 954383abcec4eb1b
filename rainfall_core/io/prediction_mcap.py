"""A session's per-window predictions as an MCAP file that opens beside the original bag.

``rainfall predict MODEL SESSION --mcap OUT.mcap`` writes, for every recording of the session,
the estimate topics of :mod:`rainfall_core.io.estimate_topics` (ROS 2 messages, CDR, with their
``ros2msg`` definitions in the file, so Foxglove and any MCAP reader decode them without this
project): one message per window on each of ``/rainfall/estimate``, ``/rainfall/error_probability``,
``/rainfall/gate_probabilities``, ``/rainfall/expert_weights`` at the time of the window's last
frame, the disdrometer's readings on ``/rainfall/disdrometer`` and the crop and exclusion boxes on
``/rainfall/boxes``. Windows outside the ground truth's kept pieces are written too (their
``target_mmh`` is NaN): the file covers the whole recording, as the inspector's timeline does.

MCAP **metadata records** describe the run so that a data platform can search for it (Foxglove's
``weather:rain`` style queries): ``rainfall`` holds ``weather = rain``, the predicted and measured
rate range, the sensor, the model's id (SHA-256 of its file) and settings, the session and its
recordings. The file is written by the ``mcap`` library (chunked, zstd, CRCs) into a temporary file
beside ``OUT`` and renamed at the end. rosbags, which writes the project's bags, has no way to add
metadata records, hence the second writer for this one kind of file.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.io import estimate_topics as T

#: Metadata record name of the run's description.
METADATA_NAME = "rainfall"


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class McapSummary:
    """What was written: messages per topic, windows, recordings and the metadata record."""

    path: Path
    counts: dict[str, int]
    windows: int
    metadata: dict[str, str]


def _fmt(v: float) -> str:
    return "" if not math.isfinite(v) else f"{v:.2f}"


def write_prediction_mcap(path: str | os.PathLike[str], cfg: Any, model: Any, timelines: list[Any], *,
                          model_id: str, model_file: str = "", cutoff: float | None = None) -> McapSummary:
    """Write ``timelines`` (one :class:`rainfall_core.timeline.RecordingTimeline` per recording of
    ``cfg``, a ``DatasetConfig``, with ``model``'s posterior) to ``path`` (see the module docstring)."""
    from mcap.writer import CompressionType, Writer

    from rainfall_core import settings as S
    from rainfall_core.fileio import atomic_open
    from rainfall_core.io.rostypes import ros2_typestore

    ts = T.register_types(ros2_typestore())
    cutoff = S.CUTOFF.default if cutoff is None else float(cutoff)
    thresholds = [float(h) for h in model.thresholds_]
    ranges = np.asarray(model.expert_ranges_, float)
    support = tuple(float(v) for v in model.support)
    duration = float(cfg.duration_s)
    session = cfg.session
    messages: list[tuple[int, str, str, Any]] = []  # (log time ns, topic, msgtype, message)
    windows = 0
    pred_lo, pred_hi, meas_lo, meas_hi = math.inf, -math.inf, math.inf, -math.inf
    boxes = T.scene_boxes(cfg.box, cfg.gate)
    for tl in timelines:
        if len(tl.frame_t_s):
            t0 = int(round(float(tl.frame_t_s[0]) * 1e9))
            messages.append((t0, T.BOXES_TOPIC, T.MSG_MARKER_ARRAY, T.marker_array(ts, boxes, t0)))
        post = tl.posterior
        for i in range(len(tl.window_t_s)):
            rate = float(post["prediction_mmh"][i])
            if not math.isfinite(rate):
                continue
            row = {k: post[k][i] for k in post}
            fields = T.window_fields(row, thresholds_mmh=thresholds, expert_ranges_mmh=ranges, support_mmh=support,
                                     window_center_s=float(tl.window_t_s[i]), window_duration_s=duration,
                                     cutoff=cutoff, target_mmh=float(tl.target_mmh[i]))
            stamp = int(round(float(tl.window_end_s[i]) * 1e9))
            for topic in T.WINDOW_TOPICS:
                messages.append((stamp, topic, T.msgtype(topic), T.ros_message(ts, topic, fields[topic], stamp)))
            windows += 1
            pred_lo, pred_hi = min(pred_lo, rate), max(pred_hi, rate)
        for t, r in zip(tl.trace.t_s, tl.trace.raw_mmh):
            if not math.isfinite(float(r)):
                continue
            stamp = int(round(float(t) * 1e9))
            messages.append((stamp, T.DISDROMETER_TOPIC, T.msgtype(T.DISDROMETER_TOPIC),
                             T.ros_message(ts, T.DISDROMETER_TOPIC, {"rate_mmh": float(r)}, stamp)))
            meas_lo, meas_hi = min(meas_lo, float(r)), max(meas_hi, float(r))
    messages.sort(key=lambda m: (m[0], m[1]))
    metadata = {
        "weather": "rain", "software": "lidar-rainfall", "session": str(session.name),
        "recordings": ",".join(tl.recording for tl in timelines), "sensor": str(session.sensor),
        "model_id": model_id, "model_file": model_file, "model_depth": str(int(model.depth)),
        "model_thresholds_mmh": ",".join(f"{h:g}" for h in thresholds),
        "features": ",".join(getattr(model, "feature_names_", None) or ()),
        "crop_size_m": f"{cfg.box.size_m:g}", "window_duration_s": f"{duration:g}", "step_s": f"{cfg.step_s:g}",
        "noise": cfg.noise.mode, "windows": str(windows),
        "rate_min_mmh": _fmt(pred_lo), "rate_max_mmh": _fmt(pred_hi),
        "disdrometer_min_mmh": _fmt(meas_lo), "disdrometer_max_mmh": _fmt(meas_hi),
        "cutoff": f"{cutoff:g}",
    }
    counts: dict[str, int] = {}
    with atomic_open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="ros2", library="lidar-rainfall")
        channels: dict[str, int] = {}
        for _t, topic, mtype, _m in messages:
            if topic not in channels:
                text, _ = ts.generate_msgdef(mtype, ros_version=2)
                schema = w.register_schema(name=mtype, encoding="ros2msg", data=text.encode())
                channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
        for t, topic, mtype, msg in messages:
            w.add_message(channels[topic], log_time=t, data=ts.serialize_cdr(msg, mtype), publish_time=t)
            counts[topic] = counts.get(topic, 0) + 1
        w.add_metadata(METADATA_NAME, metadata)
        w.finish()
    return McapSummary(Path(path), counts, windows, metadata)
