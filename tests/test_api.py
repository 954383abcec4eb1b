"""The inspector API over a regression problem given directly (no session): models, training jobs,
predict, uncertainty filter, evaluation points, limits and error paths."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import wait_job

from app.server import create_app
from app.state import DatasetSettings, InspectorState
from rainfall_core.errors import ConfigError, DataError
from rainfall_core.evaluation import filter_by_error_prob
from rainfall_core.model import ModelConfig
from rainfall_core.model.tree import PRESETS, level_order, validate_thresholds
from rainfall_core.problem import make_problem

NAMES = ["mean_count", "std_count", "mean_intensity", "std_intensity"]


def _windows(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Features that carry the rain rate non-linearly, plus noise (like count and intensity)."""
    y = rng.uniform(0.5, 60.0, n)
    X = np.column_stack([20 * y ** 0.8 + rng.normal(0, 8, n), 3 + 0.1 * y + rng.normal(0, 0.5, n),
                         12 - 0.05 * y + rng.normal(0, 0.4, n), rng.normal(1, 0.2, n)])
    return X, y


@pytest.fixture(scope="module")
def state() -> Iterator[InspectorState]:
    rng = np.random.default_rng(7)
    Xt, yt = _windows(rng, 500)
    Xv, yv = _windows(rng, 120)
    s = InspectorState(problem=make_problem(Xt, yt, Xv, yv, NAMES))
    s.train(ModelConfig(), DatasetSettings(None), name="first")
    yield s
    s.close()


@pytest.fixture(scope="module")
def client(state: InspectorState) -> Iterator[TestClient]:
    with TestClient(create_app(state, viser_port=8765, max_body_bytes=200_000)) as c:
        yield c


def _wait_job(client: TestClient, job_id: str, timeout_s: float = 60.0) -> dict:
    return wait_job(client, f"/api/jobs/{job_id}", timeout_s)


# ---- service ------------------------------------------------------------------------------

def test_health_config_and_openapi(client: TestClient) -> None:
    assert client.get("/api/health").json()["status"] == "ok"
    cfg = client.get("/api/config").json()
    assert cfg["viser_port"] == 8765 and cfg["active_model_id"] == "m1" and cfg["session_ids"] == []
    assert cfg["default_thresholds_mmh"]["2"] == [20.0, 10.0, 40.0]
    # The arrangement the page applies to its ascending thresholds is the core's level order.
    assert set(cfg["threshold_level_order"]) == {str(d) for d in range(7)}
    for d, positions in cfg["threshold_level_order"].items():
        ascending = [float(10 * (i + 1)) for i in range(2 ** int(d) - 1)]
        assert [ascending[i] for i in positions] == list(level_order(ascending))
    for d, preset in PRESETS["primary"].items():
        assert [sorted(preset)[i] for i in cfg["threshold_level_order"][str(d)]] == list(preset)
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/api/sessions", "/api/predict", "/api/models", "/api/jobs/{job_id}", "/api/models/{model_id}/filter",
              "/api/models/{model_id}/filter/curve", "/api/models/{model_id}/points",
              "/api/sessions/{session_id}/recordings/{recording}/frames/{index}",
              "/api/sessions/{session_id}/recordings/{recording}/features"):
        assert p in paths
    assert client.get("/docs").status_code == 200


def test_page_and_plotly_are_served_locally(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200 and "Threshold editor" in page.text
    assert 'src="/vendor/plotly.min.js"' in page.text and "https://" not in page.text
    js = client.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000 and "javascript" in js.headers["content-type"]
    assert "refreshFilter" in client.get("/static/app.js").text


@pytest.mark.parametrize("path", ["/static/../pyproject.toml", "/static/%2e%2e/pyproject.toml",
                                  "/static/..%2f..%2fpyproject.toml", "/static/%2e%2e/app/state.py"])
def test_static_path_traversal_is_refused(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404
    assert "build-backend" not in r.text and "InspectorState" not in r.text


def test_sessions_empty_and_unknown_session_is_404(client: TestClient) -> None:
    assert client.get("/api/sessions").json() == []
    r = client.get("/api/sessions/nope")
    assert r.status_code == 404 and "nope" in r.json()["detail"]
    assert client.get("/api/sessions/nope/recordings/a/frames").status_code == 404


# ---- models -------------------------------------------------------------------------------

def test_models_list_get_and_metrics(client: TestClient, state: InspectorState) -> None:
    models = client.get("/api/models").json()
    first = next(m for m in models if m["id"] == "m1")
    assert first["active"] and first["depth"] == 2 and first["thresholds_mmh"] == [20.0, 10.0, 40.0]
    assert first["feature_names"] == NAMES and isinstance(first["train_time_s"], float)
    assert client.get("/api/models/active").json()["id"] == state.active_model_id
    metrics = client.get("/api/models/m1/metrics").json()
    assert set(metrics) == {"model", "train", "val"}  # rainfall_core.evaluation.evaluate, the one schema
    assert set(metrics["val"]) == {"metrics", "retention", "calibration"}  # a hand-made problem: no truth
    assert metrics["val"]["metrics"]["rmse"] == pytest.approx(state.model("m1").metrics["val"]["metrics"]["rmse"])
    assert first["metrics"]["val"] == metrics["val"]["metrics"]  # the listing carries the metrics block
    assert first["truth"] == {} and first["reference"] == {}


def test_unknown_model_and_job_are_404(client: TestClient) -> None:
    for path in ("/api/models/m999", "/api/models/m999/metrics", "/api/models/m999/filter",
                 "/api/models/m999/filter/curve", "/api/models/m999/points", "/api/jobs/j999"):
        r = client.get(path)
        assert r.status_code == 404, path
        assert "999" in r.json()["detail"]
    assert client.post("/api/models/m999/activate").status_code == 404


def test_training_job_reports_progress_and_adds_a_model(client: TestClient, state: InspectorState) -> None:
    active_before = state.active_model_id
    r = client.post("/api/models", json={"depth": 1, "thresholds": [25], "name": "one gate"})
    assert r.status_code == 202
    job = _wait_job(client, r.json()["id"])
    assert job["status"] == "done" and job["progress"] == 1.0 and job["error"] is None
    model = client.get(f"/api/models/{job['model_id']}").json()
    assert model["name"] == "one gate" and model["depth"] == 1 and model["thresholds_mmh"] == [25.0]
    assert not model["active"] and state.active_model_id == active_before
    assert model["metrics"]["val"]["rmse"] > 0
    assert any(j["id"] == job["id"] for j in client.get("/api/jobs").json())


def test_thresholds_are_taken_in_level_order_with_the_cores_rule(client: TestClient) -> None:
    job = _wait_job(client, client.post("/api/models", json={"depth": 2, "thresholds": [18, 8, 45]}).json()["id"])
    assert client.get(f"/api/models/{job['model_id']}").json()["thresholds_mmh"] == [18.0, 8.0, 45.0]
    n_jobs = len(client.get("/api/jobs").json())
    for wrong in ([45, 8, 18], [8, 18, 45]):  # any other order is refused, with the core's own message
        r = client.post("/api/models", json={"depth": 2, "thresholds": wrong})
        assert r.status_code == 422
        with pytest.raises(ConfigError) as core:
            validate_thresholds(wrong, 2)
        assert r.json()["detail"] == f"thresholds: {core.value}"
    assert len(client.get("/api/jobs").json()) == n_jobs  # nothing was queued


def test_activate_switches_the_served_model(client: TestClient, state: InspectorState) -> None:
    job = _wait_job(client, client.post("/api/models", json={"depth": 1, "thresholds": [15]}).json()["id"])
    r = client.post(f"/api/models/{job['model_id']}/activate")
    assert r.status_code == 200 and r.json()["active"]
    assert client.get("/api/config").json()["active_model_id"] == job["model_id"]
    x = state.problem(DatasetSettings(None)).X_val[:1].tolist()
    assert client.post("/api/predict", json={"features": x}).json()["model_id"] == job["model_id"]
    client.post("/api/models/m1/activate")
    assert state.active_model_id == "m1"


@pytest.mark.parametrize("body, words", [
    ({"depth": 2, "thresholds": [5, 15]}, ["depth 2 needs 3 thresholds", "got 2"]),
    ({"depth": 9}, ["depth", "less than or equal to 6"]),
    ({"depth": 2, "thresholds": [10, 10, 30]}, ["thresholds: threshold 2 (level order) = 10", "left subtree"]),
    ({"depth": 1, "thresholds": [-3]}, ["positive number of mm/h"]),
    ({"depth": 1, "crop_size_m": 15}, ["need a session"]),
    ({"depth": 1, "noise": "sometimes"}, ["noise"]),
    ({"depth": 1, "colour": "red"}, ["colour", "Extra inputs are not permitted"]),
    ({"depth": "two"}, ["depth", "valid integer"]),
])
def test_invalid_training_requests_get_422_naming_the_field(client: TestClient, body: dict, words: list[str]) -> None:
    n_jobs = len(client.get("/api/jobs").json())
    r = client.post("/api/models", json=body)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert isinstance(detail, str)
    for w in words:
        assert w in detail
    assert len(client.get("/api/jobs").json()) == n_jobs  # nothing was queued


def test_failed_job_reports_its_error_and_the_previous_model_keeps_serving(
        client: TestClient, state: InspectorState, monkeypatch: pytest.MonkeyPatch) -> None:
    from rainfall_core.model import MixtureOfExperts

    def broken_fit(self, *args, **kwargs):
        raise DataError("gate 1 could not be trained: the features hold NaN")

    active, n_models = state.active_model_id, len(state.models())
    x = state.problem(DatasetSettings(None)).X_val[:3].tolist()
    before = client.post("/api/predict", json={"features": x}).json()
    monkeypatch.setattr(MixtureOfExperts, "fit", broken_fit)
    job = _wait_job(client, client.post("/api/models", json={"depth": 2, "activate": True}).json()["id"])
    assert job["status"] == "failed" and job["model_id"] is None
    assert "gate 1 could not be trained" in job["error"]
    assert state.active_model_id == active and len(state.models()) == n_models
    after = client.post("/api/predict", json={"features": x})
    assert after.status_code == 200 and after.json() == before


# ---- predict ------------------------------------------------------------------------------

def test_predict_one_vector_returns_the_whole_posterior(client: TestClient, state: InspectorState) -> None:
    x = state.problem(DatasetSettings(None)).X_val[:1]
    r = client.post("/api/predict", json={"features": x.tolist(), "model_id": "m1", "grid_points": 801})
    assert r.status_code == 200
    body = r.json()
    model = state.model("m1").model
    pred, err = model.predict(x)
    assert body["prediction_mmh"][0] == pytest.approx(pred[0]) and body["error_prob"][0] == pytest.approx(err[0])
    assert len(body["gate_probs"][0]) == 3 and len(body["expert_weights"][0]) == 4
    assert sum(body["expert_weights"][0]) == pytest.approx(1.0)
    assert body["window_lo_mmh"][0] < body["prediction_mmh"][0] < body["window_hi_mmh"][0]
    grid, pdf = np.array(body["grid_mmh"]), np.array(body["pdf"][0])
    assert grid[0] == 0.0 and grid[-1] == 400.0 and len(pdf) == 801
    assert np.trapezoid(pdf, grid) == pytest.approx(1.0, abs=0.02)
    assert body["thresholds_mmh"] == [20.0, 10.0, 40.0] and body["feature_names"] == NAMES


def test_predict_many_vectors(client: TestClient, state: InspectorState) -> None:
    X = np.tile(state.problem(DatasetSettings(None)).X_train, (2, 1))[:1000]
    body = client.post("/api/predict", json={"features": X.tolist(), "model_id": "m1"}).json()
    assert len(body["prediction_mmh"]) == 1000 and np.array(body["gate_probs"]).shape == (1000, 3)
    assert body["pdf"] is None
    np.testing.assert_allclose(body["prediction_mmh"], state.model("m1").model.predict(X)[0])


@pytest.mark.parametrize("body, status, words", [
    ({"features": [[1.0, 2.0]]}, 422, ["takes 4 features", "length 2"]),
    ({"features": [[1.0, 2.0, 3.0, 4.0], [1.0]]}, 422, ["same length"]),
    ({"features": []}, 422, ["features", "at least 1"]),
    ({"features": [[1, 2, 3, "x"]]}, 422, ["features.0.3"]),
    ({"features": [[1, 2, 3, 4]], "grid_points": 5000}, 422, ["grid_points"]),
    ({"features": [[1, 2, 3, 4]], "model_id": "m404"}, 404, ["m404"]),
    ({"vectors": [[1, 2, 3, 4]]}, 422, ["features", "Field required"]),
])
def test_invalid_predict_requests(client: TestClient, body: dict, status: int, words: list[str]) -> None:
    r = client.post("/api/predict", json=body)
    assert r.status_code == status
    for w in words:
        assert w in r.json()["detail"]


def test_predict_refuses_non_finite_values(client: TestClient) -> None:
    r = client.post("/api/predict", content=b'{"features": [[1, 2, NaN, 4]]}',
                    headers={"content-type": "application/json"})
    assert r.status_code == 422 and "non-finite" in r.json()["detail"]


def test_body_size_limit(client: TestClient) -> None:
    big = {"features": [[1.0, 2.0, 3.0, 4.0]] * 20_000}  # ~400 kB of JSON, limit 200 kB here
    r = client.post("/api/predict", json=big)
    assert r.status_code == 413 and "larger than 200000 bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: the limit applies to the streamed body
        yield b'{"features": ['
        for _ in range(20_000):
            yield b"[1.0, 2.0, 3.0, 4.0],"
        yield b"[1, 2, 3, 4]]}"

    r = client.post("/api/predict", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.get("/api/health").status_code == 200


# ---- uncertainty filter and evaluation points ---------------------------------------------

def test_filter_matches_the_evaluation_module(client: TestClient, state: InspectorState) -> None:
    problem = state.problem(DatasetSettings(None))
    pred, err = state.model("m1").model.predict(problem.X_val)
    for cutoff in (0.1, 0.25, 0.6):
        body = client.get(f"/api/models/m1/filter?cutoff={cutoff}&split=val").json()
        expect = filter_by_error_prob(problem.y_val, pred, err, cutoff)
        assert body["n"] == len(problem.y_val) and body["n_kept"] == expect.n_kept
        assert body["retention"] == pytest.approx(expect.retention)
        assert body["rmse_all_mmh"] == pytest.approx(float(np.sqrt(np.mean((problem.y_val - pred) ** 2))))
        if expect.n_kept:
            assert body["rmse_mmh"] == pytest.approx(expect.rmse)
    low, high = (client.get(f"/api/models/m1/filter?cutoff={c}").json() for c in (0.05, 0.9))
    assert low["retention"] <= high["retention"]
    assert client.get("/api/models/active/filter?split=all").json()["n"] == len(problem.y_train) + len(problem.y_val)


@pytest.mark.parametrize("query, words", [("cutoff=1.5", ["cutoff", "less than or equal to 1"]),
                                          ("cutoff=abc", ["cutoff"]), ("split=test", ["split", "'train'"])])
def test_invalid_filter_queries(client: TestClient, query: str, words: list[str]) -> None:
    r = client.get(f"/api/models/m1/filter?{query}")
    assert r.status_code == 422
    for w in words:
        assert w in r.json()["detail"]


def test_filter_curve(client: TestClient) -> None:
    c = client.get("/api/models/m1/filter/curve?split=train").json()
    assert len(c["cutoffs"]) == len(c["rmse_mmh"]) == len(c["retention"]) > 1
    assert np.all(np.diff(c["cutoffs"]) >= 0) and np.all(np.diff(c["retention"]) >= -1e-12)
    assert c["retention"][-1] == pytest.approx(1.0)


def test_evaluation_points(client: TestClient, state: InspectorState) -> None:
    problem = state.problem(DatasetSettings(None))
    p = client.get("/api/models/m1/points").json()
    n_train, n_val = len(problem.y_train), len(problem.y_val)
    assert p["split"].count("train") == n_train and p["split"].count("val") == n_val
    np.testing.assert_allclose(p["target_mmh"], np.concatenate([problem.y_train, problem.y_val]))
    pred, err = state.model("m1").model.predict(np.vstack([problem.X_train, problem.X_val]))
    np.testing.assert_allclose(p["prediction_mmh"], pred)
    np.testing.assert_allclose(p["error_prob"], err)


def test_models_report_training_targets_outside_their_support(state: InspectorState, client: TestClient) -> None:
    from rainfall_core.model import MixtureOfExperts

    problem = state.problem(DatasetSettings(None))
    narrow = MixtureOfExperts(depth=0, support=(0.0, 30.0)).fit(problem.X_train, problem.y_train,
                                                                feature_names=list(problem.feature_names))
    entry = state.add_model(narrow, settings=DatasetSettings(None), name="narrow", activate=False)
    infos = {m["id"]: m for m in client.get("/api/models").json()}
    assert infos[entry.id]["warnings"] and "outside the model's support 0-30 mm/h" in infos[entry.id]["warnings"][0]
    first = next(m for m in infos.values() if m["name"] == "first")
    assert first["warnings"] == []


def test_model_and_split_are_one_dependency_each(client: TestClient, state: InspectorState) -> None:
    """Every /api/models/{model_id}/... route resolves the model with deps.model_entry ('active' allowed,
    unknown: 404) and every evaluation route reads ?split= with deps.split_query (same rule, same text)."""
    active = state.active_model_id
    for path in ("", "/metrics", "/filter", "/filter/curve", "/points"):
        assert client.get(f"/api/models/active{path}").status_code == 200, path
        assert client.get(f"/api/models/{active}{path}").status_code == 200, path
        assert client.get(f"/api/models/nope{path}").status_code == 404, path
    assert client.post("/api/models/active/activate").json()["id"] == active
    for path in ("/filter", "/filter/curve"):
        assert client.get(f"/api/models/active{path}").json()["split"] == "val"
        assert client.get(f"/api/models/active{path}?split=train").json()["split"] == "train"
        r = client.get(f"/api/models/active{path}?split=test")
        assert r.status_code == 422
        assert r.json()["detail"].startswith("query.split: Input should be 'train', 'val' or 'all'")
    paths = client.get("/openapi.json").json()["paths"]
    docs = {[p for p in paths[f"/api/models/{{model_id}}{path}"]["get"]["parameters"] if p["name"] == name][0]
            .get("description") for path in ("/filter", "/filter/curve") for name in ("split", "model_id")}
    assert len(docs) == 2 and None not in docs  # one description per parameter, shared by both routes
