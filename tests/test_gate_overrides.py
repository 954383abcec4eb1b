"""Exclusion boxes and the intensity range as dataset settings a request overrides
(rainfall_core.settings.DatasetSettings): validation, keying, the pipeline config, the API
(training, crop sweep, frames, config) and the view drawing the boxes of the active model."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from rainfall_core import settings as S
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError
from rainfall_core.io.session import load_session
from rainfall_core.settings import DatasetSettings

BOX = [-5.0, 0.0, -1.0, 5.0, 5.0, 4.0]  # the left half of the default 10 m crop box


@pytest.mark.parametrize("kwargs, message", [
    ({"exclude_boxes": [[1, 0, 0, 0, 1, 1]]}, r"exclude_boxes\[0\] = .*x_min must be below x_max"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1]]}, r"exclude_boxes\[0\] must be 6 numbers"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1, float("inf")]]}, r"exclude_boxes\[0\] must be 6 numbers.*<= 100 m"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1, 1]] * (S.MAX_EXCLUDE_BOXES + 1)}, f"at most {S.MAX_EXCLUDE_BOXES} exclusion"),
    ({"intensity_min": 30.0, "intensity_max": 20.0}, r"intensity_min \(30\) must not be above intensity_max \(20\)"),
    ({"intensity_max": 256.0}, r"'intensity_max' must be >= 0 and <= 255"),
    ({"intensity_min": -1.0}, r"'intensity_min' must be >= 0 and <= 255"),
])
def test_bad_gate_settings_are_refused_naming_the_rule(kwargs, message) -> None:
    with pytest.raises(ConfigError, match=message):
        DatasetSettings("s", **kwargs)


def test_the_gate_enters_the_key_only_when_set() -> None:
    plain = DatasetSettings("s")
    assert plain.features_key() == (10.0, 10.0, 1.0, "none", S.PLATFORMS)  # what it was before the gate
    assert set(plain.as_dict()) == {"session_id", "crop_size_m", "duration_s", "noise"} and not plain.gate_overridden
    boxed = DatasetSettings("s", exclude_boxes=[BOX])  # a list of lists becomes hashable tuples
    assert boxed.exclude_boxes == (tuple(BOX),) and hash(boxed) == hash(DatasetSettings("s", exclude_boxes=(BOX,)))
    none = DatasetSettings("s", exclude_boxes=[])  # "no boxes" is an override, not the manifest's choice
    ranged = DatasetSettings("s", intensity_min=0, intensity_max=20)
    keys = {plain.features_key(), boxed.features_key(), none.features_key(), ranged.features_key()}
    assert len(keys) == 4 and len({plain, boxed, none, ranged}) == 4
    assert boxed.as_dict()["exclude_boxes"] == [BOX] and ranged.as_dict()["intensity_max"] == 20.0
    assert DatasetSettings(**boxed.as_dict()) == boxed  # model files record it; it reads back


def test_from_settings_applies_the_override_over_the_manifest(sim_session_dir) -> None:
    from dataclasses import replace

    session = load_session(sim_session_dir)
    gated = replace(session, feature_defaults={**session.feature_defaults, "exclude_boxes": [BOX],
                                               "intensity_min": 0.0, "intensity_max": 200.0})
    manifest = DatasetConfig.from_settings(gated, DatasetSettings("s"))
    assert [b.as_list() for b in manifest.gate.exclusions] == [BOX] and manifest.gate.intensity_range == (0.0, 200.0)
    other = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
    cfg = DatasetConfig.from_settings(gated, DatasetSettings("s", exclude_boxes=[other], intensity_max=20.0))
    assert [b.as_list() for b in cfg.gate.exclusions] == [other]
    assert cfg.gate.intensity_range == (0.0, 20.0)  # the manifest's minimum, the override's maximum
    assert DatasetConfig.from_settings(gated, DatasetSettings("s", exclude_boxes=[])).gate.exclusions == ()
    with pytest.raises(ConfigError, match="intensity_min .* must not be above"):
        DatasetConfig.from_settings(replace(gated, feature_defaults={**gated.feature_defaults, "intensity_min": 50.0}),
                                    DatasetSettings("s", intensity_max=20.0))


@pytest.fixture(scope="module")
def service(trained_state):
    from helpers import free_port

    from app.server import create_app
    from app.viewer import InspectorViewer

    viewer = InspectorViewer(trained_state, port=free_port(), per_client=False)
    try:
        yield TestClient(create_app(trained_state)), trained_state, viewer
    finally:
        viewer.stop()


def _wait(client, path, job, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    while job["status"] in ("queued", "running") and time.monotonic() < deadline:
        time.sleep(0.2)
        job = client.get(path.format(job["id"])).json()
    assert job["status"] == "done", job.get("error")
    return job


def test_a_training_request_with_a_box_trains_on_fewer_points_and_records_it(service) -> None:
    client, state, viewer = service
    assert not viewer.exclusion_boxes.visible  # the simulated session's manifest has no boxes
    default = state.model()
    job = client.post("/api/models", json={"exclude_boxes": [BOX], "intensity_min": 0, "intensity_max": 255,
                                           "activate": True, "name": "boxed"}).json()
    assert job["dataset"]["exclude_boxes"] == [BOX]
    job = _wait(client, "/api/jobs/{}", job)
    m = client.get(f"/api/models/{job['model_id']}").json()
    assert m["dataset"]["exclude_boxes"] == [BOX] and m["details"]["gate"] == {"exclude_boxes": [BOX],
                                                                              "intensity_range": [0.0, 255.0]}
    entry = state.model(m["id"])
    boxed, plain = state.problem(entry.settings), state.problem(default.settings)
    col = list(plain.feature_names).index("mean_count")
    assert boxed.X_train[:, col].mean() < 0.7 * plain.X_train[:, col].mean()  # about half the crop box removed
    assert not np.allclose(boxed.X_train, plain.X_train)
    # The view adopts the active model's gate: it draws the box and shows no point inside it.
    assert viewer.exclusion_boxes.visible and viewer.settings.exclude_boxes == (tuple(BOX),)
    pts = np.asarray(viewer.exclusion_boxes.points).reshape(-1, 3)
    assert pts.min(axis=0).tolist() == BOX[:3] and pts.max(axis=0).tolist() == BOX[3:]
    assert "excluded: box 1" in viewer.status_md.content
    shown = viewer.frames[viewer.index].points
    assert len(shown) == 0 or np.all(shown["y"] < 0.0)
    # Frames endpoint with the same override: fewer points per frame than without it.
    rec = state.session(state.session_ids[0]).recordings[0].name
    base = f"/api/sessions/{state.session_ids[0]}/recordings/{rec}/frames"
    q = {"exclude_boxes": json.dumps([BOX]), "start": 300, "stop": 340}

    def listed(params):
        r = client.get(base, params=params)
        while r.status_code == 202:
            time.sleep(0.2)
            r = client.get(base, params=params)
        assert r.status_code == 200, r.text
        return np.array(r.json()["n_points"])

    gated_n, plain_n = listed(q), listed({"start": 300, "stop": 340})
    assert gated_n.sum() < plain_n.sum() and np.all(gated_n <= plain_n)
    client.post(f"/api/models/{default.id}/activate")  # back to the manifest's gate
    assert viewer.settings.exclude_boxes is None and not viewer.exclusion_boxes.visible


@pytest.mark.parametrize("body, message", [
    ({"exclude_boxes": [[1, 0, 0, 0, 1, 1]]}, "x_min must be below x_max"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1]]}, "at least 6"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1, 1e6]]}, "less than or equal to 100"),
    ({"exclude_boxes": [[0, 0, 0, 1, 1, 1]] * (S.MAX_EXCLUDE_BOXES + 1)}, f"at most {S.MAX_EXCLUDE_BOXES}"),
    ({"intensity_min": 30, "intensity_max": 20}, "must not be above intensity_max"),
    ({"intensity_max": 300}, "less than or equal to 255"),
])
def test_bad_gate_requests_get_422_naming_the_field(service, body, message) -> None:
    client, state, _ = service
    for path in ("/api/models", "/api/crop-sweep"):
        r = client.post(path, json=body)
        assert r.status_code == 422 and message in json.dumps(r.json()), (path, r.text)
    rec = state.session(state.session_ids[0]).recordings[0].name
    params = {k: json.dumps(v) if k == "exclude_boxes" else v for k, v in body.items()}
    r = client.get(f"/api/sessions/{state.session_ids[0]}/recordings/{rec}/frames", params=params)
    assert r.status_code == 422, r.text
    r = client.get(f"/api/sessions/{state.session_ids[0]}/recordings/{rec}/frames", params={"exclude_boxes": "[[1,"})
    assert r.status_code == 422 and "exclude_boxes: not JSON" in r.json()["detail"]


def test_the_config_describes_the_gate_and_the_sweep_takes_it(service) -> None:
    client, state, _ = service
    params = client.get("/api/config").json()["settings"]["params"]
    assert params["intensity_min"]["minimum"] == 0 and params["intensity_max"]["maximum"] == 255
    assert params["exclude_boxes"]["minimum"] == -100 and params["exclude_boxes"]["maximum"] == 100
    assert client.get("/api/config").json()["settings"]["max_exclude_boxes"] == S.MAX_EXCLUDE_BOXES
    job = client.post("/api/crop-sweep", json={"sizes_m": [10.0], "exclude_boxes": [BOX]}).json()
    assert job["gate"] == {"exclude_boxes": [BOX]}
    job = _wait(client, "/api/crop-sweep/{}", job)
    (row,) = job["rows"]
    m = client.get(f"/api/models/{row['model_id']}").json()
    assert m["details"]["gate"]["exclude_boxes"] == [BOX] and m["details"]["crop_size_m"] == 10.0
