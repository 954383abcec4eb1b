"""``rainfall serve --foxglove``: a headless Foxglove client (the WebSocket protocol over loopback)
receives the noise cloud, the boxes and the estimate topics of a pcap replay, stamped with the
sensor's time; a session's playback follows the inspector's time cursor; a port in use is one line
naming it, exit 2."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest
from foxglove_probe import FoxgloveTestClient, cloud_points
from helpers import free_port, get_json, start_cli, stop_cli, wait_port
from test_live_serve import model_file, pcap_session  # noqa: F401  (fixtures)

from rainfall_core.io import estimate_topics as T

pytestmark = pytest.mark.slow


def test_live_pcap_replay_reaches_a_foxglove_client(pcap_session, model_file):  # noqa: F811
    port, viser_port, fox = free_port(), free_port(), free_port()
    pcap = pcap_session.recordings[0].bag
    proc = start_cli(["serve", "--live", f"pcap:{pcap}?rate=realtime", "--model", str(model_file), "--port", str(port),
                      "--viser-port", str(viser_port), "--foxglove", str(fox)])
    client = None
    try:
        wait_port(proc, fox)
        client = FoxgloveTestClient(fox)
        client.wait_for(lambda c: c.of(T.ESTIMATE_TOPIC) and c.of(T.NOISE_TOPIC) and c.of(T.BOXES_TOPIC), 60)
        info = client.server_info
        assert info is not None
        ads = {c["topic"]: c for c in client.channels.values()}
        assert ads[T.NOISE_TOPIC]["schemaName"] == "foxglove.PointCloud"
        assert ads[T.BOXES_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
        for topic in (*T.WINDOW_TOPICS, T.STATUS_TOPIC):
            assert ads[topic]["encoding"] == "json" and ads[topic]["schemaName"] == T.json_schema(topic)["title"]
            assert json.loads(ads[topic]["schema"]) == T.json_schema(topic)
        # the cloud: float32 x y z intensity in the lidar frame, stamped with the revolution's time
        t_cloud, cloud = client.of(T.NOISE_TOPIC)[-1]
        pts = cloud_points(cloud)
        assert cloud.frame_id == T.FRAME_ID and len(pts) > 0 and np.all(np.abs(pts[:, :2]) <= 5.0 + 1e-3)
        assert cloud.timestamp.seconds * 10**9 + cloud.timestamp.nanos == t_cloud
        t0 = float(pcap_session.segments[0].start_s)
        assert t0 - 1 <= t_cloud * 1e-9 <= t0 + 30  # the capture's time, not the wall clock
        # the estimate: a rate with its band, stamped with the sensor time of the window's last frame
        t_est, est = client.of(T.ESTIMATE_TOPIC)[-1]
        assert est["timestamp"]["sec"] * 10**9 + est["timestamp"]["nsec"] == t_est
        assert 0.0 <= est["band_lo_mmh"] <= est["rate_mmh"] <= est["band_hi_mmh"] <= 400.0
        assert est["window_duration_s"] == 2.0 and est["target_mmh"] is None
        assert est["window_center_s"] < t_est * 1e-9
        client.wait_for(lambda c: c.of(T.ERROR_TOPIC) and c.of(T.GATES_TOPIC) and c.of(T.EXPERTS_TOPIC), 10)
        gates = client.of(T.GATES_TOPIC)[-1][1]
        assert gates["thresholds_mmh"] == [20.0] and len(gates["probabilities"]) == 1
        assert abs(sum(client.of(T.EXPERTS_TOPIC)[-1][1]["weights"]) - 1.0) < 1e-9
        box = client.of(T.BOXES_TOPIC)[-1][1].entities[0].cubes[0]
        assert box.size.x == 10.0 and box.size.z == 5.0
        # the same estimate the live API has for that step
        trace = get_json(f"http://127.0.0.1:{port}/api/live/trace?since=-1")
        steps = {round(s["t_s"] * 1e9): s for s in trace["steps"] if "posterior" in s}
        assert steps[t_est]["posterior"]["prediction_mmh"] == est["rate_mmh"]
        # and the status of that step says it has an estimate (the model matches the stream)
        status = client.wait_for(lambda c: [m for t, m in c.of(T.STATUS_TOPIC) if t == t_est], 10)[-1]
        assert status["has_estimate"] is True and status["reason"] == "" and status["differing"] == []
    finally:
        if client is not None:
            client.close()
        stop_cli(proc)


def test_foxglove_port_in_use_is_one_line(pcap_session, model_file, tmp_path):  # noqa: F811
    pcap = pcap_session.recordings[0].bag
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        for argv in (["serve", "--live", f"pcap:{pcap}", "--model", str(model_file)],
                     ["serve", str(pcap_session.root), "--model", str(model_file)]):
            proc = subprocess.run([sys.executable, "-m", "app.cli", *argv, "--port", str(free_port()),
                                   "--viser-port", str(free_port()), "--foxglove", f"127.0.0.1:{busy}"],
                                  capture_output=True, text=True, timeout=120)
            lines = proc.stderr.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1, proc.stderr
            assert f"127.0.0.1:{busy}" in lines[0] and "--foxglove" in lines[0], lines
    bad = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--live", f"pcap:{pcap}", "--model",
                          str(model_file), "--foxglove", "localhost:99999"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "1..65535" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_parse_address():
    from app.foxglove.publisher import parse_address
    from rainfall_core.errors import ConfigError

    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address("[::1]:9001") == ("::1", 9001)
    for bad in ("", "x", "host:", "1:2:x", "[::1]9000", "70000"):
        with pytest.raises(ConfigError):
            parse_address(bad)
