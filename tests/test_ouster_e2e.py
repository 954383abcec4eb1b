"""The Ouster path end to end, as the Velodyne one is tested: a simulated OS1-64 session of pcap
recordings (with their metadata JSON beside them) -> packets -> decode -> the simulator's points;
``rainfall inspect`` / ``features`` read the capture; ``serve --live pcap:`` follows it in the
page, the 3D view and Foxglove; ``--record`` writes a session that reads back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from foxglove_probe import FoxgloveTestClient
from helpers import free_port, start_cli, wait_port
from scipy.spatial import cKDTree
from test_browser import browser  # noqa: F401  (the module-scoped chromium fixture)
from test_live_e2e import _follow, _stop, demo_live
from test_live_serve import _wait, model_file  # noqa: F401  (fixture)
from test_live_sources import PRESET

from rainfall_core.io import estimate_topics as T
from rainfall_core.simulation import load_preset


def ouster_preset(root, return_mode: str = "strongest"):
    """The tiny live preset with the simulated OS1-64 (1024 columns, 10 Hz)."""
    (root / "tiny.toml").write_text(PRESET.replace('sensor = "vlp32c"', 'sensor = "os1-64"')
                                    .replace('return_mode = "dual"', f'return_mode = "{return_mode}"'))
    return load_preset(root / "tiny.toml")


@pytest.fixture(scope="module")
def ouster_session(tmp_path_factory):
    from rainfall_core.live.simsensor import write_pcap_session

    root = tmp_path_factory.mktemp("ouster-e2e")
    return write_pcap_session(ouster_preset(root), root / "session", progress=False)


def test_simulate_packets_decode_same_points(tmp_path):
    """simulate -> packets -> decode: the simulator's points, both return modes (range to 1 mm, the
    range field's unit; angles exact: an Ouster column fires every beam at once)."""
    from rainfall_core.io.ouster_decoder import decode_stream
    from rainfall_core.live.simsensor import frame_packets, sensor_frames, sensor_metadata

    for mode in ("strongest", "dual"):
        preset = ouster_preset(tmp_path, mode)
        frame = next(sensor_frames(preset, max_frames=1))
        packets, times = frame_packets(frame, preset.sensor, frame_id=1)
        meta = sensor_metadata(preset.sensor)
        assert meta.profile.name == ("RNG19_RFL8_SIG16_NIR16_DUAL" if mode == "dual" else "RNG19_RFL8_SIG16_NIR16")
        (t, pts), = decode_stream(list(packets), meta, times)
        assert t == pytest.approx(frame.t_s, abs=1e-6)
        src = np.column_stack([frame.points[k] for k in "xyz"]).astype(float)
        got = np.column_stack([pts[k] for k in "xyz"]).astype(float)
        dist, nearest = cKDTree(src).query(got)
        assert len(got) == len(src) > 10_000 and len(np.unique(nearest)) == len(src)
        assert dist.max() < 1e-3
        np.testing.assert_array_equal(np.sort(pts["ring"]), np.sort(frame.points["ring"]))


def test_inspect_and_features_read_the_capture(ouster_session, tmp_path, capsys):
    from app.cli import main
    from rainfall_core.problem import load_problem

    pcap = ouster_session.recordings[0].bag
    assert pcap.with_suffix(".json").is_file()
    assert main(["inspect", str(pcap)]) == 0
    out = capsys.readouterr().out
    assert "OS-1-64" in out and "100" in out
    problem = tmp_path / "p.npz"
    assert main(["features", str(ouster_session.root), "--out", str(problem), "--duration", "2", "--workers", "1",
                 "--quiet"]) == 0
    p = load_problem(problem)
    assert p.X_train.shape[0] >= 2 and np.all(np.isfinite(p.X_train)) and p.X_train[:, 0].min() > 0


def test_live_api_and_record_on_an_ouster_capture(ouster_session, model_file, tmp_path):  # noqa: F811
    from test_predict_mcap import read_mcap

    from app.live.service import LiveService, load_live_model
    from rainfall_core import pipeline
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.session import load_session

    model, extra, name = load_live_model(str(model_file), None)
    record = tmp_path / "recorded"
    csv = tmp_path / "disdro.csv"
    t0 = float(ouster_session.segments[0].start_s)
    csv.write_text("time,rain_rate_mmh\n" + "".join(f"{t0 + 0.2 * k:.1f},{20 + (k % 3)}\n" for k in range(55)))
    svc = LiveService(f"pcap:{ouster_session.recordings[0].bag}?rate=fast", model, extra, model_name=name,
                      disdrometer=f"csv:{csv}", record_dir=str(record), learn_s=1.0)
    svc.start()
    try:
        assert _wait(lambda: svc.source.stats.ended and svc.runner.frames_done >= 95)
        st = svc.runner.status()
        assert st["source"]["kind"] == "pcap" and st["source"]["rejected_packets"] == 0
        assert st["source"]["lost_packets"] == 0 and st["windows"] >= 3 and st["healthy"], st
    finally:
        svc.stop()
    rec = load_session(record)
    assert rec.sensor == "os1-64" and rec.feature_defaults["noise"] == "background"
    cfg = DatasetConfig.load(record, duration_s=2.0, step_s=1.0, cache=False)
    problem = pipeline.build_problem(cfg, progress=False, workers=1)
    assert problem.X_train.shape[0] >= 3 and np.all(np.isfinite(problem.X_train))
    topics, _, _ = read_mcap(next((record / "bags" / "live").glob("*.mcap")))
    assert {T.NOISE_TOPIC, T.ESTIMATE_TOPIC, T.BOXES_TOPIC, *T.WINDOW_TOPICS} <= set(topics)


@pytest.mark.browser
@pytest.mark.slow
def test_serve_live_ouster_pcap_as_the_readme_runs_it(browser, ouster_session, model_file):  # noqa: F811
    """``rainfall serve --live "pcap:FILE?rate=fast" --model M --foxglove PORT`` on an Ouster
    capture: the page shows the last window's prediction, the 3D view the points, Foxglove the
    cloud and the estimate."""
    port, viser_port, fox = free_port(), free_port(), free_port()
    pcap = ouster_session.recordings[0].bag
    proc = start_cli(["serve", "--live", f"pcap:{pcap}?rate=realtime", "--model", str(model_file), "--port", str(port),
                      "--viser-port", str(viser_port), "--foxglove", str(fox)])
    client = None
    try:
        wait_port(proc, fox)
        client = FoxgloveTestClient(fox)  # before the replay ends
        st = _follow(proc, port, viser_port, browser, timeout_s=90)
        assert st["healthy"] and st["frames"] > 0 and st["error"] is None, st
        assert st["source"]["rejected_packets"] == 0 and "OS-1-64" in st["source"]["description"]
        client.wait_for(lambda c: c.of(T.NOISE_TOPIC) and c.of(T.ESTIMATE_TOPIC), 60)
    finally:
        if client is not None:
            client.close()
        if proc.poll() is None:
            _stop(proc)


@pytest.mark.slow
def test_an_ouster_capture_of_another_sensor_is_one_line(ouster_session, model_file, tmp_path):  # noqa: F811
    pcap = ouster_session.recordings[0].bag
    meta = json.loads(pcap.with_suffix(".json").read_text())
    meta["sensor_info"]["prod_sn"] = "122246000293"
    other = tmp_path / "other.json"
    other.write_text(json.dumps(meta))
    for spec, words in ((f"pcap:{pcap}?metadata={other}", "serial number"),
                        (f"pcap:{pcap}?model=VLS-128", "holds OS-1-64 packets, not VLS-128")):
        proc = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--live", spec, "--model", str(model_file),
                               "--port", str(free_port()), "--viser-port", str(free_port())],
                              capture_output=True, text=True, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and words in lines[0], proc.stderr
        assert str(pcap) in lines[0]


@pytest.mark.browser
@pytest.mark.slow
def test_demo_live_with_an_ouster_sensor(browser, tmp_path):  # noqa: F811
    """``rainfall demo --live --preset`` with a simulated OS1-64: the simulator streams Ouster
    packets over loopback to ``ouster://`` (its metadata written as the sensor would serve it) and
    the page and the 3D view follow it."""
    from test_live_e2e import DEMO_PRESET

    text = (DEMO_PRESET.replace('sensor = "vlp32c"', 'sensor = "os1-64"')
            .replace('return_mode = "dual"', 'return_mode = "strongest"'))
    st = demo_live(browser, tmp_path, text, timeout_s=300)
    assert st["source"]["kind"] == "ouster", st
