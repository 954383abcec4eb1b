"""The estimate topics: what a run of the model publishes beside the point clouds, in one place.

The same topics, with the same field names, go out live over Foxglove's WebSocket (``rainfall
serve --foxglove``), into a ``--record`` session's bag and into ``rainfall predict MODEL SESSION
--mcap``'s file, so one Foxglove layout (``sample_configs/foxglove-layout.json``) shows all three::

    topic                          bags / MCAP files (ROS 2, CDR)        live WebSocket
    /rainfall/noise                sensor_msgs/msg/PointCloud2           foxglove.PointCloud
    /rainfall/boxes                visualization_msgs/msg/MarkerArray    foxglove.SceneUpdate
    /rainfall/estimate             rainfall_msgs/msg/RainEstimate        JSON (schema rainfall_msgs/RainEstimate)
    /rainfall/error_probability    rainfall_msgs/msg/ErrorProbability    JSON
    /rainfall/gate_probabilities   rainfall_msgs/msg/GateProbabilities   JSON
    /rainfall/expert_weights       rainfall_msgs/msg/ExpertWeights       JSON
    /rainfall/disdrometer          rainfall_msgs/msg/RainRate            JSON
    /rainfall/estimate_status      (live only)                           JSON (schema rainfall_msgs/EstimateStatus)

``/rainfall/estimate_status`` says, at every moment the live WebSocket shows, whether an estimate
of it is published and, when not, why: the inspector's rule (:mod:`rainfall_core.model_match`)
shows no number from a model trained on features made another way, and Foxglove says so as the
page does (``has_estimate`` false, ``reason`` the page's note, ``differing`` the settings that
differ) instead of going silent. Bags and MCAP files hold only estimates a model stood behind, so
they have no status topic.

Every message is stamped with the sensor's time: an estimate with the time of the frame that
completed its window (``window_end_s``; the window's centre is a field), a disdrometer reading with
its own time. Units are in the field names (``_mmh`` mm/h, ``_s`` unix seconds). Field meanings
are in :data:`FIELDS`; the ROS 2 definitions (:data:`MSG_DEFINITIONS`) and the JSON schemas
(:func:`json_schema`) are made from it. A value that is not known (the target of a live window)
is NaN in CDR and null in JSON.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

NOISE_TOPIC = "/rainfall/noise"
BOXES_TOPIC = "/rainfall/boxes"
ESTIMATE_TOPIC = "/rainfall/estimate"
ERROR_TOPIC = "/rainfall/error_probability"
GATES_TOPIC = "/rainfall/gate_probabilities"
EXPERTS_TOPIC = "/rainfall/expert_weights"
DISDROMETER_TOPIC = "/rainfall/disdrometer"
STATUS_TOPIC = "/rainfall/estimate_status"
#: The frame every cloud and box is in (the sensor frame: x forward, y left, z up).
FRAME_ID = "lidar"

PACKAGE = "rainfall_msgs"

#: Per topic: (message name, [(field, ROS 2 type, what it is)]). Types: float64, float64[], bool,
#: string, string[].
FIELDS: dict[str, tuple[str, list[tuple[str, str, str]]]] = {
    ESTIMATE_TOPIC: ("RainEstimate", [
        ("rate_mmh", "float64", "the prediction: the mixture's mode with the largest windowed mass, mm/h"),
        ("band_lo_mmh", "float64", "5 % quantile of the predicted mixture, mm/h"),
        ("band_hi_mmh", "float64", "95 % quantile of the predicted mixture, mm/h"),
        ("mean_mmh", "float64", "mixture mean, mm/h"),
        ("std_mmh", "float64", "mixture standard deviation, mm/h"),
        ("window_lo_mmh", "float64", "lower end of the prediction's +-max(5 %, 5 mm/h) window, mm/h"),
        ("window_hi_mmh", "float64", "upper end of that window, mm/h"),
        ("window_center_s", "float64", "centre of the sampling window (unix s)"),
        ("window_duration_s", "float64", "length of the sampling window, s"),
        ("target_mmh", "float64", "the window's disdrometer target, mm/h (NaN / null where unknown)"),
    ]),
    ERROR_TOPIC: ("ErrorProbability", [
        ("error_prob", "float64", "probability that the prediction is off by more than its window"),
        ("cutoff", "float64", "the uncertainty filter's cutoff"),
        ("kept", "bool", "error_prob is below the cutoff: the filter keeps this estimate"),
    ]),
    GATES_TOPIC: ("GateProbabilities", [
        ("thresholds_mmh", "float64[]", "each gate's threshold h_k (level order), mm/h"),
        ("probabilities", "float64[]", "p(rate >= h_k) of each gate (level order)"),
    ]),
    EXPERTS_TOPIC: ("ExpertWeights", [
        ("weights", "float64[]", "each expert's weight (left to right: lowest to highest rate range)"),
        ("lo_mmh", "float64[]", "lower end of each expert's rate range, mm/h"),
        ("hi_mmh", "float64[]", "upper end of each expert's rate range (the support's end for the last), mm/h"),
        ("means_mmh", "float64[]", "each expert's predictive mean, mm/h"),
        ("stds_mmh", "float64[]", "each expert's predictive standard deviation, mm/h"),
    ]),
    DISDROMETER_TOPIC: ("RainRate", [
        ("rate_mmh", "float64", "the disdrometer's rain rate, mm/h"),
    ]),
    STATUS_TOPIC: ("EstimateStatus", [
        ("has_estimate", "bool", "an estimate of this moment is published on /rainfall/estimate"),
        ("model_id", "string", "the model the estimate comes (or would come) from; empty without a model"),
        ("reason", "string", "why there is no estimate (as the inspector page says it); empty when there is one"),
        ("differing", "string[]", "the settings in which the model's training features and the features shown "
                                  "differ (crop box, window duration, ...); empty when they match"),
    ]),
}

#: Topics of the estimate of one window (everything but the clouds, boxes and disdrometer).
WINDOW_TOPICS = (ESTIMATE_TOPIC, ERROR_TOPIC, GATES_TOPIC, EXPERTS_TOPIC)


def msgtype(topic: str) -> str:
    """The ROS 2 type name of an estimate topic (``rainfall_msgs/msg/RainEstimate``)."""
    return f"{PACKAGE}/msg/{FIELDS[topic][0]}"


def _msg_text(fields: Sequence[tuple[str, str, str]]) -> str:
    lines = ["std_msgs/Header header"]
    for name, kind, what in fields:
        lines.append(f"# {what}")
        lines.append(f"{kind} {name}")
    return "\n".join(lines) + "\n"


#: ROS 2 ``.msg`` text of every estimate type, by type name.
MSG_DEFINITIONS: dict[str, str] = {msgtype(t): _msg_text(f) for t, (_n, f) in FIELDS.items()}


def register_types(typestore: Any) -> Any:
    """Add the ``rainfall_msgs`` types to a rosbags typestore (once; returns it)."""
    from rosbags.typesys import get_types_from_msg

    missing = {name: text for name, text in MSG_DEFINITIONS.items() if name not in typestore.types}
    for name, text in missing.items():
        typestore.register(get_types_from_msg(text, name))
    return typestore


def json_schema(topic: str) -> dict[str, Any]:
    """The JSON schema of an estimate topic's live messages (``timestamp`` {sec, nsec} first)."""
    kinds: dict[str, dict[str, Any]] = {"float64": {"type": ["number", "null"]}, "bool": {"type": "boolean"},
             "float64[]": {"type": "array", "items": {"type": ["number", "null"]}}, "string": {"type": "string"},
             "string[]": {"type": "array", "items": {"type": "string"}}}
    name, fields = FIELDS[topic]
    props: dict[str, Any] = {"timestamp": {"type": "object", "description": "sensor time of the message",
                                           "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}}
    for field, kind, what in fields:
        props[field] = {**kinds[kind], "description": what}
    return {"title": f"{PACKAGE}/{name}", "type": "object", "properties": props}


# ---------------------------------------------------------------------------------------------
# Values


def _finite_or_nan(v: Any) -> float:
    f = float(v)
    return f if math.isfinite(f) else math.nan


def window_fields(row: Mapping[str, Any], *, thresholds_mmh: Sequence[float], expert_ranges_mmh: np.ndarray,
                  support_mmh: Sequence[float], window_center_s: float, window_duration_s: float,
                  cutoff: float, target_mmh: float = math.nan) -> dict[str, dict[str, Any]]:
    """The fields of the :data:`WINDOW_TOPICS` for one window's posterior.

    ``row``: one window of :data:`rainfall_core.timeline.POSTERIOR_KEYS` (scalars; ``gate_probs``
    (K,), ``expert_weights`` / ``expert_means_mmh`` / ``expert_stds_mmh`` (M,)). ``expert_ranges_mmh``:
    (M, 2) the model's ``expert_ranges_`` (an open upper end is written as the support's end).
    """
    ranges = np.asarray(expert_ranges_mmh, float).reshape(-1, 2)
    hi = np.where(np.isfinite(ranges[:, 1]), ranges[:, 1], float(support_mmh[1]))
    err = float(row["error_prob"])
    return {
        ESTIMATE_TOPIC: {"rate_mmh": float(row["prediction_mmh"]), "band_lo_mmh": float(row["band_lo_mmh"]),
                         "band_hi_mmh": float(row["band_hi_mmh"]), "mean_mmh": float(row["mean_mmh"]),
                         "std_mmh": float(row["std_mmh"]), "window_lo_mmh": float(row["window_lo_mmh"]),
                         "window_hi_mmh": float(row["window_hi_mmh"]), "window_center_s": float(window_center_s),
                         "window_duration_s": float(window_duration_s), "target_mmh": _finite_or_nan(target_mmh)},
        ERROR_TOPIC: {"error_prob": err, "cutoff": float(cutoff), "kept": bool(err < cutoff)},
        GATES_TOPIC: {"thresholds_mmh": [float(h) for h in thresholds_mmh],
                      "probabilities": [float(p) for p in np.asarray(row["gate_probs"], float)]},
        EXPERTS_TOPIC: {"weights": [float(w) for w in np.asarray(row["expert_weights"], float)],
                        "lo_mmh": [float(v) for v in ranges[:, 0]], "hi_mmh": [float(v) for v in hi],
                        "means_mmh": [float(v) for v in np.asarray(row["expert_means_mmh"], float)],
                        "stds_mmh": [float(v) for v in np.asarray(row["expert_stds_mmh"], float)]},
    }


def status_fields(*, has_estimate: bool, model_id: str | None = None, reason: str = "",
                  differing: Sequence[str] = ()) -> dict[str, Any]:
    """The fields of :data:`STATUS_TOPIC` (``reason``: empty when there is an estimate)."""
    return {"has_estimate": bool(has_estimate), "model_id": model_id or "", "reason": "" if has_estimate else reason,
            "differing": [str(d) for d in differing]}


def live_row(posterior: Mapping[str, Any], support_mmh: Sequence[float]) -> dict[str, Any]:
    """A live step's posterior (``rainfall_core.live.stream.posterior_dict``) as a timeline row,
    with the 5-95 % band from the mixture's exact CDF."""
    from rainfall_core.model.pdf_grid import mixture_quantiles
    from rainfall_core.timeline import BAND_QUANTILES

    w = np.asarray(posterior["expert_weights"], float)[None, :]
    m = np.asarray(posterior["expert_means_mmh"], float)[None, :]
    s = np.asarray(posterior["expert_stds_mmh"], float)[None, :]
    lo, hi = mixture_quantiles(w, m, s, (float(support_mmh[0]), float(support_mmh[1])), BAND_QUANTILES)
    return {"prediction_mmh": posterior["prediction_mmh"], "error_prob": posterior["error_prob"],
            "mean_mmh": posterior["mean_mmh"], "std_mmh": posterior["std_mmh"],
            "window_lo_mmh": posterior["window_lo_mmh"], "window_hi_mmh": posterior["window_hi_mmh"],
            "band_lo_mmh": float(lo[0]), "band_hi_mmh": float(hi[0]), "gate_probs": posterior["gate_probs"],
            "expert_weights": w[0], "expert_means_mmh": m[0], "expert_stds_mmh": s[0]}


def json_message(fields: Mapping[str, Any], stamp_ns: int) -> dict[str, Any]:
    """A live JSON message: ``timestamp`` {sec, nsec} and the fields (non-finite numbers as null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"timestamp": {"sec": sec, "nsec": nsec}, **{k: clean(v) for k, v in fields.items()}}


def ros_message(typestore: Any, topic: str, fields: Mapping[str, Any], stamp_ns: int,
                frame_id: str = FRAME_ID) -> Any:
    """A ``rainfall_msgs`` message object of ``typestore`` (with :func:`register_types` done)."""
    from rainfall_core.io.pointcloud2 import make_header

    name, spec = FIELDS[topic]
    values: dict[str, Any] = {}
    for field, kind, _ in spec:
        v = fields[field]
        values[field] = (np.asarray(v, dtype=np.float64) if kind == "float64[]" else bool(v) if kind == "bool"
                         else str(v) if kind == "string" else [str(x) for x in v] if kind == "string[]"
                         else float(v))
    return typestore.types[msgtype(topic)](header=make_header(typestore, stamp_ns, frame_id), **values)


# ---------------------------------------------------------------------------------------------
# Boxes


@dataclass(frozen=True)
class Box:
    """One box of the scene: centre and size (m, sensor frame), colour (r, g, b, a in 0..1)."""

    name: str
    centre_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


CROP_RGBA = (0.1, 0.4, 1.0, 0.15)
EXCLUSION_RGBA = (1.0, 0.15, 0.1, 0.35)


def scene_boxes(box: Any, gate: Any = None) -> list[Box]:
    """The crop box (``preprocess.CropBox``) and the exclusion boxes of ``gate``
    (``preprocess.exclusion.PointGate`` or None) as :class:`Box` es."""
    (x0, y0, z0), (x1, y1, z1) = box.bounds
    out = [Box("crop box", ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), (x1 - x0, y1 - y0, z1 - z0), CROP_RGBA)]
    for k, ex in enumerate(getattr(gate, "exclusions", ()) or ()):
        lo, hi = np.asarray(ex.lower, float), np.asarray(ex.upper, float)
        c, s = (lo + hi) / 2, hi - lo
        out.append(Box(f"exclusion {k + 1}", (float(c[0]), float(c[1]), float(c[2])),
                       (float(s[0]), float(s[1]), float(s[2])), EXCLUSION_RGBA))
    return out


def marker_array(typestore: Any, boxes: Sequence[Box], stamp_ns: int, frame_id: str = FRAME_ID) -> Any:
    """``visualization_msgs/msg/MarkerArray`` of translucent cubes (Foxglove and RViz draw them)."""
    from rainfall_core.io.pointcloud2 import make_header

    t = typestore.types
    markers = []
    for k, b in enumerate(boxes):
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=b.centre_m[0], y=b.centre_m[1],
                                                                                 z=b.centre_m[2]),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        markers.append(t["visualization_msgs/msg/Marker"](
            header=make_header(typestore, stamp_ns, frame_id), ns="rainfall", id=k, type=1, action=0, pose=pose,
            scale=t["geometry_msgs/msg/Vector3"](x=b.size_m[0], y=b.size_m[1], z=b.size_m[2]),
            color=t["std_msgs/msg/ColorRGBA"](r=b.rgba[0], g=b.rgba[1], b=b.rgba[2], a=b.rgba[3]),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
            points=[], colors=[], texture_resource="",
            texture=t["sensor_msgs/msg/CompressedImage"](header=make_header(typestore, 0, ""), format="",
                                                         data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text=b.name, mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False))
    return t["visualization_msgs/msg/MarkerArray"](markers=markers)


MSG_MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
