"""serve --live on a pcap replay: the API and page follow the stream, --record writes a session
that the feature pipeline reads as is."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_live_sources import PRESET

from rainfall_core.io.session import load_session
from rainfall_core.live.simsensor import write_pcap_session
from rainfall_core.model import save_model
from rainfall_core.model.moe import MixtureOfExperts
from rainfall_core.simulation import load_preset


@pytest.fixture(scope="module")
def pcap_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("live-serve")
    (root / "tiny.toml").write_text(PRESET)
    return write_pcap_session(load_preset(root / "tiny.toml"), root / "session", progress=False)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    rng = np.random.default_rng(0)
    names = ["mean_count", "std_count", "mean_range", "std_range", "mean_mst", "std_mst"]
    X = np.column_stack([rng.uniform(0, 400, 300), rng.uniform(0, 20, 300), rng.uniform(3, 6, 300),
                         rng.uniform(0, 0.2, 300), rng.uniform(0.5, 0.7, 300), rng.uniform(0, 0.05, 300)])
    y = X[:, 0] / 10 + rng.normal(0, 1, 300)
    m = MixtureOfExperts(depth=1, thresholds=(20.0,), max_iter=100).fit(X, np.clip(y, 0, None), feature_names=names)
    path = tmp_path_factory.mktemp("model") / "live.rfm"
    save_model(m, path, extra={"dataset": {"crop_size_m": 10.0, "duration_s": 2.0, "step_s": 1.0,
                                           "noise": "background"}})
    return path


def _wait(pred, timeout_s=60.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_live_api_and_record(pcap_session, model_file, tmp_path):
    from app.live.service import LiveService, load_live_model
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState
    from rainfall_core import pipeline
    from rainfall_core.dataset import DatasetConfig

    pcap = pcap_session.recordings[0].bag
    csv = tmp_path / "disdro.csv"
    t0 = float(load_session(pcap_session.root).segments[0].start_s)
    csv.write_text("time,rain_rate_mmh\n" + "".join(f"{t0 + 0.2 * k:.1f},{20 + (k % 3)}\n" for k in range(55)))
    model, extra, name = load_live_model(str(model_file), None)
    record = tmp_path / "recorded"
    svc = LiveService(f"pcap:{pcap}?rate=fast", model, extra, model_name=name, disdrometer=f"csv:{csv}",
                      record_dir=str(record), learn_s=1.0)
    app = create_app(InspectorState(()))
    live_router.attach(app, svc)
    client = TestClient(app)
    svc.start()
    try:
        # A fast replay is lossless: every frame is processed, none dropped.
        assert _wait(lambda: svc.source.stats.ended and svc.runner.frames_done >= 95)
        assert svc.runner.frames_dropped == 0
        info = client.get("/api/live").json()
        assert info["settings"]["noise"] == "background" and info["settings"]["duration_s"] == 2.0
        st = client.get("/api/live/status").json()
        assert st["source"]["kind"] == "pcap" and st["source"]["rejected_packets"] == 0
        assert st["disdrometer"]["readings"] == 55
        assert st["recording"]["frames"] >= 90 and st["recording"]["mb"] > 0
        tr = client.get("/api/live/trace", params={"since": -1}).json()
        windows = [s for s in tr["steps"] if "posterior" in s]
        assert len(windows) >= 3 and len(tr["readings"]) == 55
        p = windows[-1]["posterior"]
        assert 0.0 <= p["error_prob"] <= 1.0 and len(p["gate_probs"]) == 1
        step = client.get("/api/live/step").json()
        assert len(step["posterior"]["pdf"]) == len(step["posterior"]["grid_mmh"])
        assert client.get("/api/live/step", params={"seq": 10**6}).status_code == 404
        assert client.get("/api/live/trace", params={"since": 10**6, "wait_s": 0.2}).json()["steps"] == []
        assert client.get("/api/live/trace", params={"wait_s": 99}).status_code == 422
        pts = client.get("/api/live/points", params={"max_points": 5}).json()
        assert len(pts["x_m"]) <= 5
        page = client.get("/live")
        assert page.status_code == 200 and "live.js" in page.text
        assert client.get("/static/live.js").status_code == 200
    finally:
        svc.stop()
    # The recording is a session the batch pipeline reads as is.
    rec = load_session(record)
    assert rec.topics.cloud == "/lidar/points" and rec.feature_defaults["noise"] == "background"
    cfg = DatasetConfig.load(record, duration_s=2.0, step_s=1.0, cache=False)
    problem = pipeline.build_problem(cfg, progress=False, workers=1)
    assert problem.X_train.shape[0] >= 3 and np.all(np.isfinite(problem.X_train))
    # Beside the clouds, the estimate topics: read back with the mcap library, not the project's reader.
    from test_predict_mcap import read_mcap

    from rainfall_core.io import estimate_topics as T
    topics, schemas, _ = read_mcap(next((record / "bags" / "live").glob("*.mcap")))
    assert set(topics) == {"/lidar/points", T.NOISE_TOPIC, T.BOXES_TOPIC, T.DISDROMETER_TOPIC, *T.WINDOW_TOPICS}
    # every frame's noise points once the background is learnt
    assert len(topics[T.NOISE_TOPIC]) == sum(not st["learning"] for st in tr["steps"]) >= 80
    assert len(topics[T.DISDROMETER_TOPIC]) == 55 and len(topics[T.BOXES_TOPIC]) == 1
    est = topics[T.ESTIMATE_TOPIC]
    assert len(est) == len(windows) and all(len(topics[t]) == len(est) for t in T.WINDOW_TOPICS)
    last = est[-1][1]
    assert last.rate_mmh == p["prediction_mmh"] and last.band_lo_mmh <= last.rate_mmh <= last.band_hi_mmh
    assert math.isnan(last.target_mmh) and last.window_duration_s == 2.0
    assert topics[T.ERROR_TOPIC][-1][1].error_prob == p["error_prob"]
    # stamped with the sensor time of the frame that completed the window
    assert est[-1][0] == round(windows[-1]["t_s"] * 1e9)


def test_live_router_without_stream():
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState
    app = create_app(InspectorState(()))
    app.include_router(live_router.router)
    r = TestClient(app).get("/api/live/status")
    assert r.status_code == 404 and "serve --live" in r.json()["detail"]


def test_faults_are_counted_and_a_dead_thread_is_unhealthy(pcap_session, model_file):
    """An exception in a frame step is counted with its cause and the next frame is processed;
    a worker that dies makes the status say so (healthy false, the error, a problem in words)
    and /api/health answer 503."""
    from app.live.service import LiveService, load_live_model
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState

    model, extra, name = load_live_model(str(model_file), None)
    svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=fast", model, extra, model_name=name, learn_s=1.0)
    push, calls = svc.estimator.push, {"n": 0}

    def flaky_push(t_s, points, **kw):
        calls["n"] += 1
        if calls["n"] % 10 == 3:
            raise ValueError("year 0 is out of range")
        return push(t_s, points, **kw)

    svc.estimator.push = flaky_push
    app = create_app(InspectorState(()))
    live_router.attach(app, svc)
    client = TestClient(app)
    svc.start()
    try:
        assert _wait(lambda: svc.source.stats.ended and calls["n"] >= 95)
        st = client.get("/api/live/status").json()
        assert st["faults"]["frame"]["count"] == sum(1 for k in range(1, calls["n"] + 1) if k % 10 == 3)
        assert st["faults"]["frame"]["last"] == "ValueError: year 0 is out of range"
        assert st["frames"] == calls["n"] - st["faults"]["frame"]["count"]
        assert st["healthy"] and client.get("/api/health").status_code == 200
        assert any("frame step(s) failed" in p for p in st["problems"])
        assert st["notes"] == ["no disdrometer: the trace shows no ground truth (give --disdrometer)"]
    finally:
        svc.stop()
    # A worker that dies of something no step catches.
    svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=realtime", model, extra, model_name=name)
    app.state.live = svc

    def dying_take():
        raise MemoryError("out of memory")

    svc.runner._take = dying_take
    svc.start()
    try:
        assert _wait(lambda: not svc.runner._threads[1].is_alive(), timeout_s=10)
        st = client.get("/api/live/status").json()
        assert not st["healthy"] and not st["running"]
        assert st["threads"]["work"] == "failed: MemoryError: out of memory"
        assert "frame worker thread stopped" in st["error"]
        assert any("processing frames stopped" in p and "restart" in p for p in st["problems"])
        r = client.get("/api/health")
        assert r.status_code == 503 and r.json()["status"] == "failed"
    finally:
        svc.stop()


def test_a_model_trained_on_other_features_gives_no_live_estimate(pcap_session, tmp_path):
    """The one rule of rainfall_core.model_match on the live stream: a model whose file says it
    was trained with the session's rain-only topic (noise none) is not applied to the stream's
    background-subtracted features; /api/live says why, no window has a posterior."""
    from app.live.service import LiveService, load_live_model
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState

    rng = np.random.default_rng(1)
    names = ["mean_count", "std_count", "mean_range", "std_range", "mean_mst", "std_mst"]
    m = MixtureOfExperts(depth=0, max_iter=50).fit(rng.uniform(0, 9, (60, 6)), rng.uniform(0, 30, 60),
                                                   feature_names=names)
    path = tmp_path / "other.rfm"
    save_model(m, path, extra={"dataset": {"crop_size_m": 10.0, "duration_s": 2.0, "step_s": 1.0, "noise": "none"}})
    model, extra, name = load_live_model(str(path), None)
    svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=fast", model, extra, model_name=name,
                      learn_s=1.0)
    app = create_app(InspectorState(()))
    live_router.attach(app, svc)
    client = TestClient(app)
    svc.start()
    try:
        assert _wait(lambda: svc.source.stats.ended and svc.runner.frames_done >= 95)
        match = client.get("/api/live").json()["match"]
        assert not match["ok"] and [d["key"] for d in match["differences"]] == ["noise"]
        assert match["note"] == ("model other.rfm was trained with noise extraction 'none'; the stream makes "
                                 "'background'")
        steps = client.get("/api/live/trace", params={"since": -1}).json()["steps"]
        assert steps and not any("posterior" in s for s in steps)
    finally:
        svc.stop()


def test_the_live_views_estimate_is_a_number_only_below_the_cutoff():
    from app.live.viewer import estimate_text

    p = {"prediction_mmh": 12.34, "error_prob": 0.1, "band_lo_mmh": 2.0, "band_hi_mmh": 66.4}
    assert estimate_text(p, 0.25) == "**12.3 mm/h** (error probability 10%)"
    p["error_prob"] = 0.74
    assert estimate_text(p, 0.25) == "**uncertain** (error probability 74%) · 5–95 %: 2.0–66.4 mm/h"
    assert estimate_text(p, 0.8).startswith("**12.3 mm/h**")  # the cutoff is the shared one, not a constant
