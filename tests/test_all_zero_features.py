"""A crop box or point gate that removes every point gives all-zero features: `rainfall features`,
the API (model info and window features) and the page's models table say so, naming the stage."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient
from synthetic_session import Spec, write_session

from app.cli import main
from rainfall_core.dataset import DatasetConfig
from rainfall_core.pipeline import build_problem
from rainfall_core.problem import load_problem

WHOLE = [-60.0, -60.0, -60.0, 60.0, 60.0, 60.0]  # an exclusion box around every crop box


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return write_session(tmp_path_factory.mktemp("zero") / "s", Spec(rates_mmh=(10.0, 30.0)))


@pytest.mark.parametrize("overrides, stage", [
    ({"z_min_m": 30.0, "z_max_m": 40.0}, "the crop box (10 m, z 30..40 m)"),
    ({"exclude_boxes": [WHOLE]}, "the exclusion boxes (1, exclude_boxes)"),
    ({"intensity_min": 100.0, "intensity_max": 200.0}, "the intensity range 100..200 (intensity_min, intensity_max)"),
])
def test_the_problem_records_which_stage_removed_every_point(session, overrides, stage) -> None:
    problem = build_problem(DatasetConfig.from_session(session, cache=False, **overrides), progress=False, workers=1)
    assert float(abs(problem.X_train).max()) == 0.0  # what the warning is about
    (warning,) = problem.metadata["warnings"]
    assert warning.startswith(f"all-zero features: {stage} removes every point of the ") and "run" in warning


def test_features_with_points_warn_nothing(session) -> None:
    problem = build_problem(DatasetConfig.from_session(session, cache=False), progress=False, workers=1)
    assert "warnings" not in problem.metadata and float(problem.X_train.max()) > 0


def test_rainfall_features_warns_naming_the_gate(session, tmp_path, capsys) -> None:
    toml = session.root / "gated.toml"  # a dataset config: the manifest with an intensity gate
    toml.write_text((session.root / "session.toml").read_text().replace(
        "[features]", "[features]\nintensity_min = 100.0\n"))
    out = tmp_path / "p.npz"
    assert main(["features", str(toml), "--out", str(out), "--quiet"]) == 0  # a warning, not an error
    err = capsys.readouterr().err
    assert "rainfall: warning: all-zero features: the intensity range 100..inf (intensity_min, intensity_max)" in err
    assert load_problem(out).metadata["warnings"][0].startswith("all-zero features")


def test_the_api_names_the_gate_in_window_features_and_model_info(session) -> None:
    from app.server import create_app
    from app.state import DatasetSettings, InspectorState
    from rainfall_core.model import ModelConfig

    state = InspectorState([session])
    try:
        sid = state.session_ids[0]
        with TestClient(create_app(state)) as client:
            url = f"/api/sessions/{sid}/recordings/run/features?intensity_min=100&intensity_max=200"
            deadline = time.monotonic() + 60
            while (r := client.get(url)).status_code == 202 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert r.status_code == 200
            (warning,) = r.json()["warnings"]
            assert "the intensity range 100..200" in warning
            plain = client.get(f"/api/sessions/{sid}/recordings/run/features")
            while plain.status_code == 202 and time.monotonic() < deadline:
                time.sleep(0.2)
                plain = client.get(f"/api/sessions/{sid}/recordings/run/features")
            assert plain.json()["warnings"] == []
            base = state.default_settings(sid)
            gated = DatasetSettings(sid, crop_size_m=base.crop_size_m, duration_s=base.duration_s, noise=base.noise,
                                    step_s=base.step_s, exclude_boxes=[WHOLE])
            entry = state.train(ModelConfig(depth=1, thresholds={1: (20.0,)}), gated, activate=False)
            info = {m["id"]: m for m in client.get("/api/models").json()}[entry.id]
            assert any(w.startswith("all-zero features: the exclusion boxes") for w in info["warnings"])
    finally:
        state.close()
