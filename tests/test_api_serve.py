"""The API over the simulated session (sessions, frames, features, model files, traversal) and the
`rainfall serve` / `rainfall demo` commands."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import free_port

from app.cli import main
from app.server import create_app
from app.state import SESSION_MODEL_NAME, InspectorState
from rainfall_core.model import ModelConfig, default_thresholds, save_model


@pytest.fixture(scope="module")
def state(trained_state) -> InspectorState:
    return trained_state


@pytest.fixture(scope="module")
def client(state: InspectorState) -> Iterator[TestClient]:
    # Generous build wait: these tests read results; the 202 path is tests/test_api_load.py's (a loaded
    # machine can take longer than the default 5 s to build a whole-recording frame table).
    with TestClient(create_app(state, build_wait_s=120)) as c:
        yield c


def test_sessions_list_and_info(client: TestClient, state: InspectorState) -> None:
    sessions = client.get("/api/sessions").json()
    assert [s["id"] for s in sessions] == state.session_ids == ["sim-fixture"]
    info = client.get("/api/sessions/sim-fixture").json()
    assert info["recordings"][0]["name"] == "stationary" and info["sensor"] == "vls128"
    assert len(info["segments"]) == 4 and len(info["validation"]) == 4
    assert info["feature_defaults"]["crop_size_m"] == 10.0


def test_frame_list_is_bounded_and_pages(client: TestClient, state: InspectorState, monkeypatch) -> None:
    import app.server.routers.frames as frames_router
    from app.server import limits

    assert client.get("/api/config").json()["limits"]["max_frame_list"] == limits.MAX_FRAME_LIST
    url = "/api/sessions/sim-fixture/recordings/stationary/frames"
    frames = state.noise_frames(state.default_settings(), "stationary")
    assert len(frames) > 7
    monkeypatch.setattr(frames_router, "MAX_FRAME_LIST", 7)
    r = client.get(url)
    assert r.status_code == 422
    assert "max_frame_list = 7" in r.json()["detail"] and "start and stop" in r.json()["detail"]
    r = client.get(f"{url}?start=0&stop=8")  # refused from the query alone
    assert r.status_code == 422 and "max_frame_list = 7" in r.json()["detail"]
    assert client.get(f"{url}?start=5&stop=2").status_code == 422
    t_s, n_points, start = [], [], 0
    while start < len(frames):
        page = client.get(f"{url}?start={start}&stop={start + 7}").json()
        assert page["count"] == len(frames) and page["start"] == start and len(page["t_s"]) <= 7
        assert page["stop"] == min(start + 7, len(frames))
        t_s += page["t_s"]
        n_points += page["n_points"]
        start += 7
    assert n_points == [len(f.points) for f in frames]
    assert t_s == pytest.approx([float(f.t_s) for f in frames])
    tail = client.get(f"{url}?start={len(frames) - 3}").json()  # no stop: to the end, within the bound
    assert tail["n_points"] == [len(f.points) for f in frames[-3:]] and tail["stop"] == len(frames)
    past = client.get(f"{url}?start={len(frames) + 5}").json()
    assert past["t_s"] == [] and past["start"] == past["stop"] == len(frames)


def test_frames_list_and_points(client: TestClient, state: InspectorState) -> None:
    listing = client.get("/api/sessions/sim-fixture/recordings/stationary/frames").json()
    frames = state.noise_frames(state.default_settings(), "stationary")
    assert listing["count"] == len(frames) and listing["n_points"] == [len(f.points) for f in frames]
    i = int(np.argmax(listing["n_points"]))
    body = client.get(f"/api/sessions/sim-fixture/recordings/stationary/frames/{i}").json()
    assert body["n_points"] == len(frames[i].points) and body["t_s"] == pytest.approx(frames[i].t_s)
    np.testing.assert_allclose(body["x_m"], frames[i].points["x"], rtol=1e-6)
    np.testing.assert_allclose(body["intensity"], frames[i].points["intensity"], rtol=1e-6)
    assert max(np.abs(body["x_m"]).max(), np.abs(body["y_m"]).max()) <= 5.0 + 1e-6  # inside the 10 m box
    thin = client.get(f"/api/sessions/sim-fixture/recordings/stationary/frames/{i}?decimate=4").json()
    assert len(thin["x_m"]) == len(range(0, body["n_points"], 4)) and thin["n_points"] == body["n_points"]
    capped = client.get(f"/api/sessions/sim-fixture/recordings/stationary/frames/{i}?max_points=10").json()
    assert 0 < len(capped["x_m"]) <= 10
    raw = client.get(f"/api/sessions/sim-fixture/recordings/stationary/frames/{i}?kind=raw&max_points=5000").json()
    assert raw["kind"] == "raw" and raw["n_points"] > body["n_points"] and len(raw["x_m"]) <= 5000


@pytest.mark.parametrize("path, status, word", [
    ("/api/sessions/sim-fixture/recordings/nope/frames", 404, "nope"),
    ("/api/sessions/sim-fixture/recordings/stationary/frames/999999", 404, "999999"),
    ("/api/sessions/sim-fixture/recordings/stationary/frames/0?decimate=0", 422, "decimate"),
    ("/api/sessions/sim-fixture/recordings/stationary/frames/0?kind=all", 422, "kind"),
    ("/api/sessions/sim-fixture/recordings/stationary/features?crop_size_m=500", 422, "crop_size_m"),
    ("/api/sessions/sim-fixture/recordings/stationary/features?duration_s=0.35", 422, "whole number of frames"),
    ("/api/sessions/sim-fixture/recordings/stationary/features?noise=magic", 422, "noise"),
])
def test_frame_and_feature_errors(client: TestClient, path: str, status: int, word: str) -> None:
    r = client.get(path)
    assert r.status_code == status and word in r.json()["detail"]


def test_window_features_match_the_model_inputs(client: TestClient, state: InspectorState) -> None:
    body = client.get("/api/sessions/sim-fixture/recordings/stationary/features").json()
    assert body["feature_names"] == list(state.model().model.feature_names_)
    X = np.array(body["X"])
    assert X.shape == (len(body["t_s"]), len(body["feature_names"])) and len(X) > 10
    targets = np.array([np.nan if v is None else v for v in body["target_mmh"]])
    # The kept windows are the problem's rows (tests/test_timeline.py); here the trimmed stretches
    # are shorter than a 10 s window, so every window lies in a kept piece and has a target.
    problem = state.problem(state.default_settings())
    assert np.isfinite(targets).sum() == len(problem.y_train) + len(problem.y_val)
    # The posterior the viewer shows for a window is what /api/predict gives for its features.
    pred = client.post("/api/predict", json={"features": X[:3].tolist()}).json()["prediction_mmh"]
    np.testing.assert_allclose(pred, state.timeline(state.default_settings(), "stationary").prediction_mmh[:3])


def test_training_with_another_crop_box(client: TestClient, state: InspectorState) -> None:
    import time

    job = client.post("/api/models", json={"depth": 1, "thresholds": [20], "crop_size_m": 8, "name": "8 m"}).json()
    deadline = time.monotonic() + 300
    while job["status"] in ("queued", "running") and time.monotonic() < deadline:
        time.sleep(0.1)
        job = client.get(f"/api/jobs/{job['id']}").json()
    assert job["status"] == "done", job
    model = client.get(f"/api/models/{job['model_id']}").json()
    assert model["dataset"]["crop_size_m"] == 8.0 and model["metrics"]["train"]["n"] > 0


def test_model_files_inside_the_session_only(client: TestClient, state: InspectorState, sim_session_dir) -> None:
    models_dir = sim_session_dir / "models"
    models_dir.mkdir(exist_ok=True)
    path = models_dir / "d1.rfm"
    entry = state.train(ModelConfig(depth=1), state.default_settings(), activate=False)
    save_model(entry.model, path, extra={"dataset": state.default_settings().as_dict()})
    try:
        assert "models/d1.rfm" in client.get("/api/sessions/sim-fixture").json()["model_files"]
        r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": "models/d1.rfm"})
        assert r.status_code == 200 and r.json()["depth"] == 1 and r.json()["source"] == "file"
        for bad in ("../session.toml", "models/../../x.rfm", "/etc/passwd", "models/%2e%2e/%2e%2e/x"):
            r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": bad})
            assert r.status_code in (403, 404), bad
            if ".." in bad or bad.startswith("/"):
                assert r.status_code == 403 and "session folder" in r.json()["detail"]
        r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": "models/none.rfm"})
        assert r.status_code == 404
        r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": "session.toml"})
        assert r.status_code == 422  # inside the folder but not a model file: a readable error
        assert client.post("/api/models/import", json={"session_id": "zzz", "path": "a.rfm"}).status_code == 404
    finally:
        path.unlink()
        models_dir.rmdir()


def test_serve_runs_both_servers_and_prints_the_urls(sim_session_dir, tmp_path, capsys, state) -> None:
    model_path = tmp_path / "given.rfm"
    save_model(state.model().model, model_path, extra={"dataset": state.default_settings().as_dict()})
    port, viser_port = free_port(), free_port()
    code = main(["serve", str(sim_session_dir), "--model", str(model_path), "--port", str(port),
                 "--viser-port", str(viser_port), "--exit-after", "1.5"])
    out = capsys.readouterr().out
    assert code == 0
    assert f"http://localhost:{port}/" in out and f"http://localhost:{viser_port}/" in out
    assert not (sim_session_dir / SESSION_MODEL_NAME).exists()  # a given model is not stored


def test_serve_without_a_model_trains_and_stores_the_default(sim_session_dir) -> None:
    from app.commands.serve import prepare_state

    stored = sim_session_dir / SESSION_MODEL_NAME
    try:
        st, entry = prepare_state(sim_session_dir, progress=False)
        assert entry.depth == 2 and entry.thresholds == tuple(default_thresholds(2)) and stored.is_file()
        st.close()
        st2, again = prepare_state(sim_session_dir, progress=False)  # reuses the stored model
        assert again.source == "file" and again.thresholds == entry.thresholds
        st2.close()
    finally:
        stored.unlink(missing_ok=True)


def test_serve_errors_are_one_line(tmp_path, capsys, sim_session_dir) -> None:
    assert main(["serve", str(tmp_path)]) == 2
    assert "not a session directory" in capsys.readouterr().err
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["serve", str(sim_session_dir), "--port", str(port)]) == 2
        err = capsys.readouterr().err
        assert f"127.0.0.1:{port}" in err and "--port" in err and "Traceback" not in err
    assert main(["serve", str(sim_session_dir), "--port", "9000", "--viser-port", "9000"]) == 2
    assert "must differ" in capsys.readouterr().err


def test_demo_reuses_a_complete_cached_session(tmp_path, monkeypatch) -> None:
    from app.commands import demo
    from rainfall_core.simulation import cache

    preset = demo.demo_preset_path()
    cached = tmp_path / cache.session_key(preset, None)
    cached.mkdir()
    (cached / cache.COMPLETE_MARKER).write_text(cache._marker_text(preset, None), encoding="utf-8")

    def must_not_run(*args, **kwargs):
        raise AssertionError("the complete cached session was simulated again")

    monkeypatch.setattr("rainfall_core.simulation.simulate_session", must_not_run)
    assert demo.ensure_demo_session(tmp_path, preset) == cached
    (cached / cache.COMPLETE_MARKER).write_text("stale\n")  # another preset: simulated again
    with pytest.raises(AssertionError, match="simulated again"):
        demo.ensure_demo_session(tmp_path, preset)


def test_one_cache_root_moves_the_demo_session_too(tmp_path, monkeypatch) -> None:
    # The demo shares the experiments' session cache, under the one cache root.
    from rainfall_core.cachefile import cache_root
    from rainfall_core.experiments.config import SessionSpec
    from rainfall_core.simulation import cache

    monkeypatch.setenv("LIDAR_RAINFALL_CACHE", str(tmp_path / "moved"))
    assert cache_root() == tmp_path / "moved" and cache.sessions_dir() == tmp_path / "moved" / "sessions"
    monkeypatch.delenv("LIDAR_RAINFALL_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.sessions_dir() == tmp_path / "xdg" / "lidar-rainfall" / "sessions"
    # One key for the demo and the experiments: the same preset and seed share a folder.
    from app.commands import demo

    preset = demo.demo_preset_path()
    spec = SessionSpec(dir=None, preset=preset, seed=3, cache_dir=tmp_path)
    assert spec.cache_key() == cache.session_key(preset, 3)


def test_serve_exits_2_when_the_port_is_taken_after_the_early_check(sim_session_dir, tmp_path, capsys, state,
                                                                   monkeypatch) -> None:
    """The port is free when checked before preparing and taken when the server binds (another
    program started meanwhile): the one-line error and exit 2, no URLs printed."""
    import app.commands.serve as serve

    model_path = tmp_path / "given.rfm"
    save_model(state.model().model, model_path, extra={"dataset": state.default_settings().as_dict()})
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        monkeypatch.setattr(serve, "check_ports", lambda **kw: None)  # both checks passed "earlier"
        code = main(["serve", str(sim_session_dir), "--model", str(model_path), "--port", str(port),
                     "--viser-port", str(free_port()), "--exit-after", "1"])
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert f"cannot listen on 127.0.0.1:{port}" in captured.err and "Traceback" not in captured.err
    assert "http://" not in captured.out


def test_a_crafted_model_file_is_a_4xx_naming_the_file(client: TestClient, state: InspectorState, sim_session_dir,
                                                       monkeypatch) -> None:
    models_dir = sim_session_dir / "models"
    models_dir.mkdir(exist_ok=True)
    crafted = models_dir / "crafted.rfm"
    np.save(models_dir / "crafted.npy", np.arange(10.0))  # a bare .npy renamed to a model file
    (models_dir / "crafted.npy").rename(crafted)
    n_models = len(state.models())
    try:
        r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": "models/crafted.rfm"})
        assert r.status_code == 422 and "models/crafted.rfm" in r.json()["detail"]

        import rainfall_core.model as model_pkg

        def exploding(path):  # whatever a loader raises on a crafted file ends as a 4xx, not a 500
            raise MemoryError("Unable to allocate 7.3 TiB")

        monkeypatch.setattr(model_pkg, "load_model", exploding)
        r = client.post("/api/models/import", json={"session_id": "sim-fixture", "path": "models/crafted.rfm"})
        assert r.status_code == 422
        assert "models/crafted.rfm" in r.json()["detail"] and "MemoryError" in r.json()["detail"]
        assert len(state.models()) == n_models and client.get("/api/health").status_code == 200
    finally:
        crafted.unlink()
        models_dir.rmdir()
