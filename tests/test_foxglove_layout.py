"""The shipped Foxglove layout (``sample_configs/foxglove-layout.json``) is the one the code builds,
and every topic and message path in it is one the project publishes."""

from __future__ import annotations

import json

from app.foxglove.layout import SHIPPED, build_layout, layout_json, layout_topics
from rainfall_core.io import estimate_topics as T


def test_shipped_layout_is_the_generated_one():
    assert SHIPPED.read_text(encoding="utf-8") == layout_json(), (
        "regenerate: python3 -m app.foxglove.layout > sample_configs/foxglove-layout.json")


def test_layout_names_only_published_topics_and_fields():
    layout = json.loads(SHIPPED.read_text(encoding="utf-8"))
    assert layout["version"] == 1
    topics, paths = layout_topics(layout)
    assert {T.NOISE_TOPIC, T.BOXES_TOPIC} <= topics
    plotted = {p.split(".")[0] for p in paths}
    assert plotted == {T.ESTIMATE_TOPIC, T.ERROR_TOPIC, T.GATES_TOPIC, T.EXPERTS_TOPIC, T.DISDROMETER_TOPIC,
                       T.STATUS_TOPIC}
    assert T.STATUS_TOPIC in paths  # why a moment has no estimate is shown, not left out
    for p in paths:
        topic, _, field = p.partition(".")
        if field:
            assert field in {f for f, _k, _w in T.FIELDS[topic][1]}, p
    # the rain rate plot: prediction, its 5-95 % band, the disdrometer trace
    assert {f"{T.ESTIMATE_TOPIC}.rate_mmh", f"{T.ESTIMATE_TOPIC}.band_lo_mmh", f"{T.ESTIMATE_TOPIC}.band_hi_mmh",
            f"{T.DISDROMETER_TOPIC}.rate_mmh"} <= paths
    three_d = layout["content"]["items"][0]["content"]
    assert three_d["config"]["topics"][T.NOISE_TOPIC]["colorField"] == "intensity"
    assert three_d["config"]["followTf"] == T.FRAME_ID
    assert build_layout().to_json()  # builds without the file
