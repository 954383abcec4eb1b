"""Exclusion boxes and the intensity range (rainfall_core.preprocess.exclusion) in the manifest,
the pipeline, the API (session, models table, crop sweep) and the view."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from fastapi.testclient import TestClient

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError
from rainfall_core.io.session import load_session
from rainfall_core.pipeline import build_problem, noise_frame
from rainfall_core.preprocess.exclusion import ExclusionBox, PointGate, parse_gate

BOX = [-5.0, 0.0, -1.0, 5.0, 5.0, 4.0]  # the left half of the default 10 m crop box


def _points(xyz_i):
    a = np.zeros(len(xyz_i), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    for k, name in enumerate(("x", "y", "z", "intensity")):
        a[name] = [p[k] for p in xyz_i]
    return a


def test_the_gate_removes_boxed_points_and_intensities_outside_the_range() -> None:
    gate = parse_gate([[0, 0, 0, 1, 1, 1]], 0.0, 20.0, "d.toml [features]")
    pts = _points([(0.5, 0.5, 0.5, 5.0), (2.0, 0.5, 0.5, 5.0), (1.0, 1.0, 1.0, 5.0), (2.0, 2.0, 2.0, 25.0),
                   (2.0, 2.0, 2.0, 20.0)])
    kept = gate.apply(pts)
    assert kept["x"].tolist() == [2.0, 2.0] and kept["intensity"].tolist() == [5.0, 20.0]  # closed box and range
    assert PointGate().apply(pts) is pts and not PointGate().active and PointGate().key == {}
    one_sided = parse_gate([], None, 10.0, "w")
    assert one_sided.intensity_range == (-np.inf, 10.0)
    with pytest.raises(ConfigError, match=r"d.toml \[features\]: exclude_boxes\[0\] = .*x_min must be below x_max"):
        parse_gate([[1, 0, 0, 0, 1, 1]], None, None, "d.toml [features]")
    with pytest.raises(ConfigError, match=r"d.toml \[features\]: exclude_boxes\[0\] must be 6 numbers"):
        parse_gate([[1, 2, 3]], None, None, "d.toml [features]")
    with pytest.raises(ConfigError, match="intensity_min .* must not be above"):
        parse_gate([], 30.0, 20.0, "d.toml [features]")
    assert ExclusionBox.from_list(BOX, "w").as_list() == BOX


def test_the_manifest_gate_reaches_the_features(sim_session_dir) -> None:
    session = load_session(sim_session_dir)
    plain = DatasetConfig.from_session(session)
    gated = DatasetConfig.from_session(session, exclude_boxes=[BOX], intensity_min=0.0, intensity_max=255.0)
    assert gated.gate.active and gated.gate.exclusions[0].as_list() == BOX
    i = 400
    rec = session.recordings[0]
    f_plain, f_gated = noise_frame(session, rec, plain, i), noise_frame(session, rec, gated, i)
    assert len(f_plain.points) > 0
    assert np.all(f_gated.points["y"] < 0.0) and len(f_gated.points) == int(np.sum(f_plain.points["y"] < 0.0))
    p_plain = build_problem(plain, progress=False, workers=1)
    p_gated = build_problem(gated, progress=False, workers=1)  # its own cache entry: not the plain table
    col = list(p_plain.feature_names).index("mean_count")
    ratio = p_gated.X_train[:, col].mean() / p_plain.X_train[:, col].mean()
    assert 0.3 < ratio < 0.7  # about half the box


def test_the_api_shows_the_gate_and_each_models_dataset(sim_session_dir) -> None:
    from app.server import create_app
    from app.state import InspectorState
    from rainfall_core.model import ModelConfig

    session = load_session(sim_session_dir)
    gated = replace(session, feature_defaults={**session.feature_defaults, "exclude_boxes": [BOX],
                                               "intensity_min": 0.0, "intensity_max": 255.0})
    state = InspectorState([gated])
    try:
        state.train(ModelConfig(), state.default_settings(), activate=True)
        client = TestClient(create_app(state))
        info = client.get("/api/sessions/sim-fixture").json()
        assert info["point_gate"] == {"exclude_boxes": [BOX], "intensity_range": [0.0, 255.0]}
        (m,) = client.get("/api/models").json()
        d = m["details"]
        problem = state.problem(state.default_settings())
        assert ((d["crop_size_m"], d["z_min_m"], d["z_max_m"], d["duration_s"], d["step_s"])
                == (10.0, -1.0, 4.0, 10.0, 1.0))
        assert d["gate"]["exclude_boxes"] == [BOX] and d["noise"] == state.default_settings().noise
        assert (d["windows_train"], d["windows_val"]) == (len(problem.y_train), len(problem.y_val))

        # Crop sweep: two sizes, rain points per frame grow with the box, each model joins the table.
        job = client.post("/api/crop-sweep", json={"sizes_m": [10.0, 6.0]}).json()
        assert job["status"] in ("queued", "running") and job["sizes_m"] == [6.0, 10.0]
        deadline = time.monotonic() + 300
        while job["status"] in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.5)
            job = client.get(f"/api/crop-sweep/{job['id']}").json()
        assert job["status"] == "done", job["error"]
        small, large = job["rows"]
        assert small["crop_size_m"] == 6.0 and large["crop_size_m"] == 10.0
        assert 0 < small["points_per_frame"] < large["points_per_frame"]
        assert small["rmse_val_mmh"] >= 0 and set(small["points_per_frame_by_rate"])
        models = {m["id"]: m for m in client.get("/api/models").json()}
        assert models[small["model_id"]]["details"]["crop_size_m"] == 6.0 and not models[small["model_id"]]["active"]
        assert models[small["model_id"]]["name"] == "crop 6 m"
        r = client.post("/api/crop-sweep", json={"sizes_m": [150.0]})  # the crop box's own rule
        assert r.status_code == 422 and "> 0 and <= 100 m" in r.json()["detail"]
        assert client.get("/api/crop-sweep/c99").status_code == 404
    finally:
        state.close()


def test_the_view_draws_the_exclusion_boxes(sim_session_dir) -> None:
    from helpers import free_port

    from app.state import InspectorState
    from app.viewer import InspectorViewer

    session = load_session(sim_session_dir)
    gated = replace(session, feature_defaults={**session.feature_defaults, "exclude_boxes": [BOX]})
    state = InspectorState([gated])
    viewer = InspectorViewer(state, port=free_port(), per_client=False)
    try:
        node = viewer.exclusion_boxes
        assert node.visible
        pts = np.asarray(node.points).reshape(-1, 3)
        assert pts.min(axis=0).tolist() == BOX[:3] and pts.max(axis=0).tolist() == BOX[3:]
        assert "excluded: box 1" in viewer.status_md.content
        assert viewer.wait_ready(120)
    finally:
        viewer.stop()
        state.close()
