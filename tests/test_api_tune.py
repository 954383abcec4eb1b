"""The page's *Suggest a tree*: tuning jobs over the API, training a leaderboard row, targets."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import wait_job
from selection_data import overfit_problem

from app.server import create_app
from app.state import InspectorState


@pytest.fixture(scope="module")
def state() -> Iterator[InspectorState]:
    s = InspectorState(problem=overfit_problem(np.random.default_rng(5)))
    s.tune_workers = 1  # the fold fits in-process: no worker start-up in the test
    yield s
    s.close()


@pytest.fixture(scope="module")
def client(state: InspectorState) -> Iterator[TestClient]:
    with TestClient(create_app(state)) as c:
        yield c




def test_tune_job_gives_a_leaderboard_and_a_row_trains_into_a_model(client: TestClient, state: InspectorState) -> None:
    r = client.post("/api/tune", json={"depths": [0, 1, 2], "degrees": [1, 2], "budget_s": 60})
    assert r.status_code == 202, r.text
    job = wait_job(client, f"/api/tune/{r.json()['id']}")
    assert job["status"] == "done", job
    lb = job["leaderboard"]
    assert job["folds"]["kind"] == "segments" and len(lb) >= 6 and job["progress"] == 1.0
    assert [row["rank"] for row in lb] == list(range(1, len(lb) + 1))
    scored = [row["rmse_mmh"] for row in lb if row["error"] is None]
    assert scored == sorted(scored)  # best first by the ranking metric (rmse)
    assert any(row["origin"] == "paper primary" and row["depth"] == 2 for row in lb)
    assert [j["id"] for j in client.get("/api/tune").json()] == [job["id"]]
    # train the best row and make it active: the model has that row's depth, degree and prior
    t = client.post(f"/api/tune/{job['id']}/rows/1/train", json={"activate": True})
    assert t.status_code == 202, t.text
    done = wait_job(client, f"/api/jobs/{t.json()['id']}")
    assert done["status"] == "done", done
    model = state.model(done["model_id"])
    assert state.active_model_id == model.id
    assert ((model.model.depth, model.model.degree, list(model.model.prior))
            == (lb[0]["depth"], lb[0]["degree"], lb[0]["prior"]))
    assert client.post(f"/api/tune/{job['id']}/rows/999/train", json={}).status_code == 404


@pytest.mark.parametrize("body, words", [
    ({"depths": [9]}, ["depths"]),
    ({"degrees": []}, ["degrees"]),
    ({"metric": "r2"}, ["metric"]),
    ({"budget_s": 0}, ["budget_s"]),
    ({"crop_size_m": 10}, ["need a session"]),
    ({"unknown": 1}, ["unknown"]),
])
def test_invalid_tune_requests_get_422(client: TestClient, body: dict, words: list[str]) -> None:
    r = client.post("/api/tune", json=body)
    assert r.status_code == 422, r.text
    assert all(w in r.json()["detail"] for w in words), r.json()


def test_unknown_tune_job_is_404(client: TestClient) -> None:
    assert client.get("/api/tune/t999").status_code == 404
    assert client.post("/api/tune/t999/rows/1/train", json={}).status_code == 404


def test_targets_show_where_the_training_windows_lie(client: TestClient, state: InspectorState) -> None:
    r = client.get("/api/targets")
    assert r.status_code == 200, r.text
    t = r.json()
    p = state.problem(state.default_settings())
    assert p.group_train is not None
    assert t["train_mmh"] == sorted(p.y_train.tolist()) and len(t["val_mmh"]) == len(p.y_val)
    assert len(t["set_points_mmh"]) == len(np.unique(p.group_train))  # one per training segment
