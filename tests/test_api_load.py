"""The server under load (issue 15): bounded caches, identical concurrent requests computed once
(single flight), feature builds off the request path (202 while they run, other requests served),
builds in a low-priority worker process."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.cache import BoundedCache, approx_nbytes
from app.server import create_app
from app.state import InspectorState
from rainfall_core.io.session import load_session

# ---- the cache ----------------------------------------------------------------------------

def test_cache_evicts_the_least_recently_used_over_its_entry_bound() -> None:
    c: BoundedCache[int] = BoundedCache("t", max_entries=2)
    c.put("a", 1)
    c.put("b", 2)
    assert c.get("a") == 1  # a is now the most recently used
    c.put("c", 3)
    assert "b" not in c and c.get("a") == 1 and c.get("c") == 3 and len(c) == 2
    assert c.stats()["evicted"] == 1


def test_cache_evicts_over_its_byte_bound_but_keeps_pinned_values() -> None:
    c: BoundedCache[np.ndarray] = BoundedCache("t", max_entries=10, max_bytes=3 * 8000)
    c.put("given", np.zeros(1000), pinned=True)
    for k in range(5):
        c.put(k, np.zeros(1000))  # 8000 bytes each
    assert "given" in c and len(c) == 3 and 4 in c and 3 in c and 0 not in c
    assert c.stats()["bytes"] == 3 * 8000
    c.put("huge", np.zeros(10_000))  # larger than the whole budget: not kept, nothing evicted for it
    assert "huge" not in c and len(c) == 3


def test_approx_nbytes_counts_arrays_inside_records() -> None:
    frames = [(float(i), np.zeros(100)) for i in range(1000)]
    assert 800_000 <= approx_nbytes(frames) < 900_000
    assert approx_nbytes({"a": np.zeros(10), "b": [np.zeros(5)]}) >= 120


def test_concurrent_misses_of_one_key_compute_once() -> None:
    c: BoundedCache[int] = BoundedCache("t", max_entries=4)
    calls, gate = [], threading.Event()

    def slow() -> int:
        calls.append(1)
        gate.wait(5)
        return 42

    results: list[int] = []
    threads = [threading.Thread(target=lambda: results.append(c.get_or_compute("k", slow))) for _ in range(4)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 5
    while c.stats()["misses"] < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    gate.set()
    for t in threads:
        t.join(5)
    assert results == [42] * 4 and len(calls) == 1 and c.stats()["computed"] == 1


def test_a_failed_computation_reaches_every_waiter_and_is_not_cached() -> None:
    c: BoundedCache[int] = BoundedCache("t", max_entries=4)
    gate = threading.Event()

    def failing() -> int:
        gate.wait(5)
        raise ValueError("broken bag")

    errors: list[str] = []

    def ask() -> None:
        try:
            c.get_or_compute("k", failing)
        except ValueError as exc:
            errors.append(str(exc))

    threads = [threading.Thread(target=ask) for _ in range(3)]
    for t in threads:
        t.start()
    while c.stats()["misses"] < 3:
        time.sleep(0.01)
    gate.set()
    for t in threads:
        t.join(5)
    assert errors == ["broken bag"] * 3 and "k" not in c
    assert c.get_or_compute("k", lambda: 7) == 7


# ---- the server ---------------------------------------------------------------------------

@pytest.fixture()
def state(sim_session_dir) -> Iterator[InspectorState]:
    s = InspectorState([load_session(sim_session_dir)])
    yield s
    s.close()


@pytest.fixture()
def counted_frame_table(monkeypatch):
    """``rainfall_core.pipeline.frame_table`` counting its calls and held until ``release`` is set."""
    import rainfall_core.pipeline as pipeline

    real = pipeline.frame_table
    calls: list[float] = []
    release = threading.Event()

    def counted(session, rec, cfg, **kw):
        calls.append(rec.name)
        release.wait(20)
        return real(session, rec, cfg, **kw)

    monkeypatch.setattr(pipeline, "frame_table", counted)
    return calls, release


def _three_concurrent_gets(state: InspectorState, url: str, calls: list, release: threading.Event) -> list:
    """GET ``url`` three times at once while the held build runs; release it; the three answers."""
    with TestClient(create_app(state, build_wait_s=30)) as client:
        answers: list = []
        threads = [threading.Thread(target=lambda: answers.append(client.get(url))) for _ in range(3)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 10
        while not calls and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # the other two requests arrive while the first build runs
        release.set()
        for t in threads:
            t.join(60)
    return answers


def test_identical_concurrent_feature_requests_build_once(state: InspectorState, counted_frame_table) -> None:
    calls, release = counted_frame_table
    rec = state.session("sim-fixture").recordings[0].name
    url = f"/api/sessions/sim-fixture/recordings/{rec}/features?crop_size_m=7"
    answers = _three_concurrent_gets(state, url, calls, release)
    assert [r.status_code for r in answers] == [200, 200, 200]
    assert len(calls) == 1  # one build for three requests
    assert answers[0].json() == answers[1].json() == answers[2].json()
    assert len(answers[0].json()["X"]) > 0


def test_a_long_build_is_answered_202_and_other_requests_are_served(state: InspectorState, counted_frame_table) -> None:
    calls, release = counted_frame_table
    rec = state.session("sim-fixture").recordings[0].name
    url = f"/api/sessions/sim-fixture/recordings/{rec}/features?crop_size_m=9"
    with TestClient(create_app(state, build_wait_s=0.2)) as client:
        try:
            r = client.get(url)
            assert r.status_code == 202
            body = r.json()
            assert body["building"] is True and "window features" in body["detail"] and r.headers["Retry-After"]
            # The build is held until `release` is set below: an answer at all means these requests
            # were not queued behind it.
            assert client.get("/api/health").status_code == 200 and client.get("/api/sessions").status_code == 200
            assert client.get(url).status_code == 202  # asking again joins the running build
        finally:
            release.set()
        deadline = time.monotonic() + 30
        while (r := client.get(url)).status_code == 202 and time.monotonic() < deadline:
            time.sleep(0.1)
    assert r.status_code == 200 and len(r.json()["t_s"]) > 0
    assert len(calls) == 1


def test_isolated_builds_run_in_a_worker_process_and_give_the_same_table(state: InspectorState) -> None:
    from dataclasses import replace

    settings = replace(state.default_settings(), crop_size_m=6.0)
    rec = state.session("sim-fixture").recordings[0].name
    here = InspectorState([state.session("sim-fixture")])
    try:
        expected = here.frame_table(settings, rec)
        expected_problem = here.problem(settings)
    finally:
        here.close()
    state.isolate_builds()
    got = state.frame_table(settings, rec)
    assert state._worker.started  # built there, not in this process
    np.testing.assert_array_equal(np.asarray(got.values), np.asarray(expected.values))
    np.testing.assert_array_equal(np.asarray(got.t_s), np.asarray(expected.t_s))
    problem = state.problem(settings)
    np.testing.assert_array_equal(problem.X_train, expected_problem.X_train)
    np.testing.assert_array_equal(problem.y_val, expected_problem.y_val)
    assert len(state.noise_frames(settings, rec)) == len(got.t_s)


def test_state_caches_are_bounded(sim_session_dir, monkeypatch) -> None:
    from dataclasses import replace

    import app.state as state_module

    monkeypatch.setitem(state_module.CACHE_BOUNDS, "timelines", (2, None))
    state = InspectorState([load_session(sim_session_dir)])
    try:
        rec = state.session("sim-fixture").recordings[0].name
        keys = [replace(state.default_settings(), crop_size_m=c) for c in (6.5, 7.5, 8.5)]
        for settings in keys:
            state.timeline(settings, rec)
        stats = {s["name"]: s for s in state.cache_stats()}
        assert stats["timelines"]["entries"] == 2 and stats["timelines"]["evicted"] == 1
        assert not state.timeline_ready(keys[0], rec) and state.timeline_ready(keys[2], rec)
        assert all(s["entries"] <= s["max_entries"] for s in stats.values())
    finally:
        state.close()


# ---- evaluation endpoints of a model whose dataset is not in memory ----------------------------

@pytest.fixture()
def counted_build_problem(monkeypatch):
    """``rainfall_core.pipeline.build_problem`` counting its calls and held until ``release`` is set."""
    import rainfall_core.pipeline as pipeline

    real = pipeline.build_problem
    calls: list = []
    release = threading.Event()

    def counted(cfg, **kw):
        calls.append(cfg)
        release.wait(20)
        return real(cfg, **kw)

    monkeypatch.setattr(pipeline, "build_problem", counted)
    return calls, release


def _model_of_an_uncached_dataset(state: InspectorState, crop_size_m: float):
    """A fitted model registered for a dataset (crop box) the state has not built (like an imported
    model, or one whose dataset was evicted)."""

    from rainfall_core.model import MixtureOfExperts

    settings = state.request_settings(None, crop_size_m=crop_size_m)
    names = list(state.dataset_config(settings).feature_names)
    rng = np.random.default_rng(3)
    y = rng.uniform(0.5, 60.0, 300)
    X = np.column_stack([20 * y ** 0.8] + [rng.normal(1, 0.2, 300) for _ in names[1:]])
    model = MixtureOfExperts(depth=0).fit(X, y, feature_names=names)
    entry = state.add_model(model, settings=settings, name="uncached", activate=False)
    assert not state.evaluation_points_ready(entry.id)
    return entry


@pytest.mark.parametrize("endpoint", ["points", "filter?cutoff=0.3", "filter/curve?split=train"])
def test_evaluation_of_an_uncached_dataset_is_built_in_the_background(
        state: InspectorState, counted_build_problem, endpoint: str) -> None:
    calls, release = counted_build_problem
    entry = _model_of_an_uncached_dataset(state, 8.5)
    url = f"/api/models/{entry.id}/{endpoint}"
    with TestClient(create_app(state, build_wait_s=0.2)) as client:
        try:
            r = client.get(url)
            assert r.status_code == 202
            body = r.json()
            assert body["building"] is True and "evaluation points are being built" in body["detail"]
            assert r.headers["Retry-After"]
            # The build is held until `release` is set below: an answer at all means these requests
            # were not queued behind it.
            assert client.get("/api/health").status_code == 200 and client.get("/api/models").status_code == 200
            assert client.get(url).status_code == 202  # asking again joins the running build
        finally:
            release.set()
        deadline = time.monotonic() + 60
        while (r := client.get(url)).status_code == 202 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert r.status_code == 200 and r.json()["model_id"] == entry.id
        assert state.evaluation_points_ready(entry.id)
        assert client.get(url).status_code == 200  # from the cache at once
    assert len(calls) == 1  # one build for every request


def test_identical_concurrent_evaluation_requests_build_once(state: InspectorState, counted_build_problem) -> None:
    calls, release = counted_build_problem
    entry = _model_of_an_uncached_dataset(state, 7.5)
    url = f"/api/models/{entry.id}/points"
    answers = _three_concurrent_gets(state, url, calls, release)
    assert [r.status_code for r in answers] == [200, 200, 200]
    assert len(calls) == 1
    assert answers[0].json() == answers[1].json() == answers[2].json()
    p = state.evaluation_points(entry.id)
    assert answers[0].json()["target_mmh"] == pytest.approx(p.target_mmh.tolist()) and len(p.target_mmh) > 0
