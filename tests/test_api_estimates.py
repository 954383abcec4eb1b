"""The API never gives a number the model would not stand behind: an estimate asked of a model on
features made otherwise is 409 with the note and both settings (the estimate endpoint and
/api/predict's ``dataset``); POST /api/models/{id}/retrain fixes it; the cutoff is shared."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import wait_job

from app.server import create_app
from app.state import InspectorState
from rainfall_core import settings as S


@pytest.fixture(scope="module")
def client(trained_state: InspectorState) -> Iterator[TestClient]:
    with TestClient(create_app(trained_state)) as c:
        yield c


def _wait_job(client: TestClient, job_id: str, timeout_s: float = 300.0) -> dict:
    return wait_job(client, f"/api/jobs/{job_id}", timeout_s)


def _get(client: TestClient, url: str, **params):
    """GET, asking again while the server answers 202 (a build runs)."""
    for _ in range(300):
        r = client.get(url, params=params)
        if r.status_code != 202:
            return r
        assert r.json()["building"] is True
        time.sleep(0.2)
    raise AssertionError("still building")


def test_an_estimate_of_the_10_m_model_on_8_m_features_is_409_with_both_settings(client, trained_state) -> None:
    state = trained_state
    sid = state.session_ids[0]
    tl = state.timeline(state.default_settings(), "stationary")
    t = float(tl.window_end_s[np.flatnonzero(tl.kind == "kept")[5]]) + 0.01
    url = f"/api/sessions/{sid}/recordings/stationary/estimate"
    ok = _get(client, url, t_s=t)
    assert ok.status_code == 200, ok.text
    e = ok.json()
    assert e["kind"] == "kept" and e["prediction_mmh"] is not None and e["cutoff"] == state.cutoff
    assert e["headline"].endswith(f"error probability {e['error_prob']:.0%}") or e["uncertain"]
    bad = client.get(url, params={"t_s": t, "crop_size_m": 8.0})
    assert bad.status_code == 409
    body = bad.json()
    assert body["detail"] == body["note"]
    assert "was trained with a 10 m box; the request asks for 8 m" in body["detail"]
    assert body["model_settings"]["crop_size_m"] == 10.0 and body["features_settings"]["crop_size_m"] == 8.0
    assert "prediction_mmh" not in body
    assert client.get(url, params={"t_s": 0.0}).status_code == 404  # no window complete then


def test_predict_with_the_settings_of_its_features(client, trained_state) -> None:
    X = trained_state.problem(trained_state.default_settings()).X_val[:3].tolist()
    assert client.post("/api/predict", json={"features": X, "dataset": {"crop_size_m": 10.0, "noise": "none"}}
                       ).status_code == 200
    r = client.post("/api/predict", json={"features": X, "dataset": {"duration_s": 5.0}})
    assert r.status_code == 409
    assert r.json()["differences"] == [{"key": "duration_s", "what": "window duration", "model": "10 s windows",
                                        "features": "5 s"}]
    assert client.post("/api/predict", json={"features": X, "dataset": {"crop_size_m": 0}}).status_code == 422


def test_retrain_trains_the_models_tree_on_the_given_settings(client, trained_state) -> None:
    state = trained_state
    first = state.active_model_id
    r = client.post(f"/api/models/{first}/retrain", json={"crop_size_m": 9.0, "activate": False})
    assert r.status_code == 202, r.text
    job = _wait_job(client, r.json()["id"])
    assert job["status"] == "done", job["error"]
    info = client.get(f"/api/models/{job['model_id']}").json()
    assert info["details"]["crop_size_m"] == 9.0 and info["thresholds_mmh"] == client.get(
        f"/api/models/{first}").json()["thresholds_mmh"]
    assert state.active_model_id == first


def test_the_cutoff_is_shared_through_the_api(client, trained_state) -> None:
    assert client.get("/api/cutoff").json() == {"cutoff": 0.25}
    assert client.get("/api/config").json()["cutoff"] == 0.25
    try:
        assert client.put("/api/cutoff", json={"cutoff": 0.4}).json() == {"cutoff": 0.4}
        assert trained_state.cutoff == 0.4 and client.get("/api/config").json()["cutoff"] == 0.4
        assert client.put("/api/cutoff", json={"cutoff": 1.5}).status_code == 422
    finally:
        client.put("/api/cutoff", json={"cutoff": 0.25})
    config = client.get("/api/config").json()
    assert config["crop_sweep"]["max_sizes"] >= 1
    # a sweep's sizes obey the crop box's one rule, served with the settings
    assert config["settings"]["params"]["crop_size_m"]["maximum"] == S.CROP_SIZE_M.maximum


def test_a_202_answer_says_how_far_the_build_is(trained_state) -> None:
    """A request that needs a feature build is answered 202 with the build's frames read and
    time left (``progress``), the same words as the page's bars."""
    state = trained_state
    sid = state.session_ids[0]
    with TestClient(create_app(state, build_wait_s=0.05)) as c:
        seen = []
        for _ in range(600):
            r = c.get(f"/api/sessions/{sid}/recordings/stationary/features", params={"crop_size_m": 13.0})
            if r.status_code == 200:
                break
            body = r.json()
            assert r.status_code == 202 and body["building"] and r.headers["Retry-After"]
            if body["progress"] is not None:
                seen.append(body["progress"])
            time.sleep(0.05)
        assert r.status_code == 200
    moving = [p for p in seen if not p["queued"] and p["total"] > 0]
    assert moving, seen
    assert all(" frames" in p["text"] for p in moving) and moving[-1]["done"] > 0
