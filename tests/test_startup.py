"""`rainfall serve`'s background start: the API and the 3D view answer while the default model is
prepared; requests needing the model get 503 with the start-up's progress until it is active."""

from __future__ import annotations

import threading

import pytest
from fastapi.testclient import TestClient
from helpers import free_port

from app.state import SESSION_MODEL_NAME, InspectorState


@pytest.fixture()
def held_training(monkeypatch):
    """Training waits for the returned event (the start-up is caught mid-way, deterministically)."""
    release = threading.Event()
    release.entered = threading.Event()  # the start-up reached the training
    original = InspectorState.train

    def train(self, *args, **kwargs):
        report = kwargs.get("progress")
        if report:
            report(0.05, "building features")
        release.entered.set()
        assert release.wait(120), "the test never released the training"
        return original(self, *args, **kwargs)

    monkeypatch.setattr(InspectorState, "train", train)
    yield release
    release.set()


def test_api_and_view_answer_while_the_default_model_is_prepared(sim_session_dir, held_training) -> None:
    from app.server import create_app
    from app.startup import start_in_background
    from app.viewer import InspectorViewer

    stored = sim_session_dir / SESSION_MODEL_NAME
    assert not stored.exists()
    state, startup = start_in_background(sim_session_dir, log=False)
    viewer = None
    try:
        assert held_training.entered.wait(60)
        client = TestClient(create_app(state, startup=startup))
        assert client.get("/api/startup").json()["status"] == "running"
        assert client.get("/api/config").json()["startup"]["stage"] == "building features"
        assert client.get("/api/sessions").status_code == 200  # what needs no model answers at once
        assert client.get("/api/models").json() == []
        r = client.post("/api/predict", json={"features": [[1.0] * 12]})
        assert r.status_code == 503 and r.headers["Retry-After"]
        body = r.json()
        assert body["starting"] is True and body["startup"]["stage"] == "building features"
        assert "being prepared" in body["detail"]
        assert client.get("/api/models/active").status_code == 503
        # The view is up (its constructor returned while the training is held) and says why it waits.
        viewer = InspectorViewer(state, port=free_port(), startup=startup, per_client=False)
        assert viewer.timeline is None and len(viewer.frames) > 0
        assert "preparing the model" in viewer.status_md.content
        assert "waiting for the model" in viewer.prediction_md.content
        assert viewer.frames.cached <= viewer.frames.max_cached  # frames are decoded on demand

        held_training.set()
        assert startup.wait(300) and startup.status == "done", startup.error
        assert startup.model_ready and stored.is_file()
        assert client.get("/api/startup").json()["progress"] == 1.0
        n_features = len(state.model().model.feature_names_)
        r = client.post("/api/predict", json={"features": [[1.0] * n_features]})
        assert r.status_code == 200
        assert viewer.wait_ready(120)
        assert viewer.timeline is not None and viewer.timeline.model_id == state.active_model_id
        assert "Prediction" in viewer.prediction_md.content and "waiting" not in viewer.prediction_md.content
    finally:
        held_training.set()
        startup.wait(300)
        if viewer is not None:
            viewer.stop()
        state.close()
        stored.unlink(missing_ok=True)


def test_a_failed_start_is_reported_and_requests_get_404_naming_it(sim_session_dir, monkeypatch) -> None:
    from app.server import create_app
    from app.startup import start_in_background
    from rainfall_core.errors import DataError

    def fail(self, *args, **kwargs):
        raise DataError("disdrometer.csv: no readings")

    monkeypatch.setattr(InspectorState, "train", fail)
    state, startup = start_in_background(sim_session_dir, log=False)
    try:
        assert startup.wait(60) and startup.status == "failed"
        client = TestClient(create_app(state, startup=startup))
        assert client.get("/api/startup").json()["error"] == "disdrometer.csv: no readings"
        r = client.post("/api/predict", json={"features": [[1.0]]})
        assert r.status_code == 404 and "start-up failed: disdrometer.csv: no readings" in r.json()["detail"]
    finally:
        state.close()
    assert not (sim_session_dir / SESSION_MODEL_NAME).exists()


def test_lazy_frames_decode_on_demand_within_a_bounded_cache(sim_session_dir) -> None:
    import numpy as np

    from app.viewer.frames import READ_AHEAD_FRAMES, LazyFrames
    from rainfall_core.io.session import load_session
    from rainfall_core.pipeline import noise_frames

    state = InspectorState([load_session(sim_session_dir)])
    settings = state.default_settings()
    assert settings.session_id is not None
    session = state.session(settings.session_id)
    rec = session.recordings[0]
    block = READ_AHEAD_FRAMES
    frames = LazyFrames.open(session, rec, state.dataset_config(settings), max_cached=3 * block)
    assert frames.decoded == 0 and len(frames) > 10
    all_frames = noise_frames(session, rec, state.dataset_config(settings))
    assert len(frames) == len(all_frames)
    last = len(frames) - 1
    for i in (0, 7, last, 7, 3):
        np.testing.assert_array_equal(frames[i].points, all_frames[i].points)
        assert frames[i].t_s == all_frames[i].t_s and frames[i].index == i
    assert frames.block == block
    # A miss decodes its aligned block in one pass; 7 and 3 were in the first block already.
    assert frames.decoded == block + (last + 1 - (last // block) * block)
    for i in range(0, 5 * block, 5):
        frames[i]
    # Past the middle of the fifth block the next block is read ahead on a thread.
    nxt = 5 * block
    deadline = __import__("time").monotonic() + 30
    while (frames._prefetching or nxt not in frames._cache) and __import__("time").monotonic() < deadline:
        __import__("time").sleep(0.02)
    assert nxt in frames._cache and nxt + block - 1 in frames._cache
    assert frames.cached <= 3 * block
    # The read-ahead gives exactly the frames random access gives (bounds between frames).
    assert frames._read_block is not None
    reader_block = frames._read_block(block, 2 * block)
    assert [f.index for f in reader_block] == list(range(block, 2 * block))
    for f in reader_block:
        np.testing.assert_array_equal(f.points, all_frames[f.index].points)
    with pytest.raises(IndexError):
        frames[len(frames)]
    decoded = frames.decoded
    streamed = list(frames)  # one pass over the bag, not one opening per frame; the cache is untouched
    assert len(streamed) == len(all_frames) and frames.decoded == decoded
    np.testing.assert_array_equal(streamed[9].points, all_frames[9].points)
    state.close()
