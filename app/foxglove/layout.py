"""The Foxglove layout shipped as ``sample_configs/foxglove-layout.json``, made with the SDK's
layout types (``foxglove.layouts``) from the topic names and fields of
:mod:`rainfall_core.io.estimate_topics`, so it cannot name a topic or field that is not published.

It serves all three sources: a live ``--foxglove`` connection, a ``--record`` session's bag and a
``rainfall predict ... --mcap`` file opened beside the original bag (the topics have the same names
and fields in each):

* a 3D panel in the sensor frame, seen from above: the rain-noise cloud coloured by intensity
  (``/rainfall/noise``, and the simulator's ``/lidar/rain_noise``), the raw cloud dimmed
  (``/lidar/points``, off by default) and the crop and exclusion boxes (``/rainfall/boxes``);
* the rain rate over time: the prediction with its 5-95 % band (dashed), the disdrometer trace
  and the window's target;
* the error probability with the uncertainty filter's cutoff;
* the gate probabilities and the expert weights (one line per gate / expert);
* the latest estimate as a message (every field, with the window it belongs to) and, beside it,
  the estimate status (live only): whether the moment shown has an estimate and, if not, why
  (a model trained with other settings than the view's or the stream's).

Regenerate the shipped file with ``python3 -m app.foxglove.layout > sample_configs/foxglove-layout.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rainfall_core.io import estimate_topics as T

#: Where the shipped layout lives (repository root relative).
SHIPPED = Path(__file__).resolve().parents[2] / "sample_configs" / "foxglove-layout.json"
#: Point clouds the 3D panel shows: (topic, visible by default).
CLOUD_TOPICS = ((T.NOISE_TOPIC, True), ("/lidar/rain_noise", True), ("/lidar/points", False))


def _series(topic: str, field: str, label: str, color: str, **kw: Any):
    import foxglove.layouts as fl

    assert field in {f for f, _k, _w in T.FIELDS[topic][1]}, (topic, field)
    return fl.PlotSeries(value=f"{topic}.{field}", label=label, color=color, enabled=True, **kw)


def build_layout():
    """The layout (a ``foxglove.layouts.Layout``)."""
    import foxglove.layouts as fl

    clouds: dict[str, Any] = {}
    for topic, visible in CLOUD_TOPICS:
        if topic == "/lidar/points":
            clouds[topic] = fl.BaseRendererPointCloudTopicSettings(visible=visible, point_size=2.0,
                                                                  color_mode="flat", flat_color="#9e9e9e66")
        else:
            clouds[topic] = fl.BaseRendererPointCloudTopicSettings(visible=visible, point_size=4.0,
                                                                  color_mode="colormap", color_field="intensity",
                                                                  color_map="turbo")
    topics: dict[str, Any] = {**clouds, T.BOXES_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True,
                                                                                              show_outlines=True)}
    three_d = fl.ThreeDeePanel(title="Rain noise (sensor frame, from above)", config=fl.ThreeDeeConfig(
        follow_tf=T.FRAME_ID, follow_mode="follow-pose", topics=topics,
        camera_state=fl.ThreeDeeCameraState(distance=22.0, perspective=False, phi=0.0, target=(0.0, 0.0, 0.0),
                                            target_offset=(0.0, 0.0, 0.0), target_orientation=(0.0, 0.0, 0.0, 1.0),
                                            theta_offset=90.0, fovy=45.0, near=0.5, far=500.0)))
    rate = fl.PlotPanel(title="Rain rate (mm/h)", config=fl.PlotConfig(
        paths=[_series(T.ESTIMATE_TOPIC, "rate_mmh", "prediction", "#d62728", line_size=2.0),
               _series(T.ESTIMATE_TOPIC, "band_lo_mmh", "5 %", "#d62728", line_style="dashed", line_size=1.0),
               _series(T.ESTIMATE_TOPIC, "band_hi_mmh", "95 %", "#d62728", line_style="dashed", line_size=1.0),
               _series(T.DISDROMETER_TOPIC, "rate_mmh", "disdrometer", "#1f77b4", line_interpolation="step"),
               _series(T.ESTIMATE_TOPIC, "target_mmh", "target (window)", "#2ca02c", line_style="dotted")],
        show_legend=True, legend_display="top", x_axis_val="timestamp", min_y_value=0.0, y_axis_label="mm/h"))
    error = fl.PlotPanel(title="Error probability", config=fl.PlotConfig(
        paths=[_series(T.ERROR_TOPIC, "error_prob", "error probability", "#9467bd"),
               _series(T.ERROR_TOPIC, "cutoff", "cutoff", "#7f7f7f", line_style="dashed")],
        show_legend=True, legend_display="top", x_axis_val="timestamp", min_y_value=0.0, max_y_value=1.0))
    gates = fl.PlotPanel(title="Gate probabilities p(rate >= threshold)", config=fl.PlotConfig(
        paths=[_series(T.GATES_TOPIC, "probabilities", "gate", "#ff7f0e", array_expansion="byIndex")],
        show_legend=True, legend_display="top", x_axis_val="timestamp", min_y_value=0.0, max_y_value=1.0))
    experts = fl.PlotPanel(title="Expert weights (low to high rate)", config=fl.PlotConfig(
        paths=[_series(T.EXPERTS_TOPIC, "weights", "expert", "#17becf", array_expansion="byIndex")],
        show_legend=True, legend_display="top", x_axis_val="timestamp", min_y_value=0.0, max_y_value=1.0))
    latest = fl.RawMessagesPanel(title="Latest estimate", config=fl.RawMessagesConfig(
        topic_path=T.ESTIMATE_TOPIC, expansion="all"))
    status = fl.RawMessagesPanel(title="Estimate status (why there is no estimate)", config=fl.RawMessagesConfig(
        topic_path=T.STATUS_TOPIC, expansion="all"))
    messages = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=latest), fl.SplitItem(proportion=1, content=status)])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=rate), fl.SplitItem(proportion=2, content=error),
        fl.SplitItem(proportion=2, content=gates), fl.SplitItem(proportion=2, content=experts),
        fl.SplitItem(proportion=2, content=messages)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as the JSON file Foxglove imports (pretty-printed, newline at the end)."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2, sort_keys=True) + "\n"


def layout_topics(layout: dict) -> tuple[set[str], set[str]]:
    """(3D panel topics, plotted message paths) of a layout dict (for the tests and users' checks)."""
    topics: set[str] = set()
    paths: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            cfg = node.get("config")
            if isinstance(cfg, dict):
                topics.update((cfg.get("topics") or {}).keys())
                paths.update(p["value"] for p in cfg.get("paths") or [] if isinstance(p, dict) and "value" in p)
                if "topicPath" in cfg:
                    paths.add(cfg["topicPath"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout)
    return topics, paths


if __name__ == "__main__":
    print(layout_json(), end="")
