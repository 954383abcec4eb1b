"""``rainfall serve SESSION --foxglove PORT``: the inspector's time cursor (``POST /api/view``)
drives what a Foxglove client gets: the frame's noise cloud at that moment, the estimate of the
newest window complete then (the timeline's own numbers), the disdrometer and the app's clock."""

from __future__ import annotations

import json
import urllib.request

import numpy as np
import pytest
from foxglove_probe import FoxgloveTestClient, cloud_points
from netutil import free_port
from test_foxglove_live import _start, _stop, _wait_port
from test_predict_mcap import model_file  # noqa: F401  (fixture)
from viser_probe import ViserTestClient

from rainfall_core.io import estimate_topics as T

pytestmark = pytest.mark.slow


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.load(r)


def test_the_time_cursor_drives_foxglove(sim_session_dir, model_file):  # noqa: F811
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.model import load_model
    from rainfall_core.pipeline import frame_table
    from rainfall_core.timeline import recording_timeline

    cfg = DatasetConfig.load(sim_session_dir, crop_size_m=10.0, duration_s=5.0)
    tl = recording_timeline(cfg, frame_table(cfg.session, "stationary", cfg), load_model(model_file))
    w = len(tl.window_t_s) // 2
    t = float(tl.window_end_s[w]) + 0.02  # just after that window's last frame (the nearest frame)
    port, viser_port, fox = free_port(), free_port(), free_port()
    proc = _start(["serve", str(sim_session_dir), "--model", str(model_file), "--port", str(port),
                   "--viser-port", str(viser_port), "--foxglove", str(fox)])
    client = None
    try:
        _wait_port(proc, fox)
        _wait_port(proc, port)
        client = FoxgloveTestClient(fox)
        client.wait_for(lambda c: len(c.channels) >= 7, 30)
        _post(f"http://127.0.0.1:{port}/api/view", {"t_s": t, "recording": "stationary"})
        est = client.wait_for(lambda c: c.of(T.ESTIMATE_TOPIC), 90)[-1]
        assert est[0] == round(float(tl.window_end_s[w]) * 1e9)
        assert est[1]["rate_mmh"] == pytest.approx(float(tl.posterior["prediction_mmh"][w]), rel=1e-12)
        assert est[1]["band_hi_mmh"] == pytest.approx(float(tl.posterior["band_hi_mmh"][w]), rel=1e-12)
        target = float(tl.target_mmh[w])
        assert (est[1]["target_mmh"] is None) == np.isnan(target)
        err = client.wait_for(lambda c: c.of(T.ERROR_TOPIC), 10)[-1][1]
        assert err["error_prob"] == pytest.approx(float(tl.posterior["error_prob"][w]), rel=1e-12)
        # the frame nearest the cursor, its noise points inside the crop box
        frame_i = int(np.argmin(np.abs(tl.frame_t_s - t)))
        t_cloud, cloud = client.wait_for(lambda c: c.of(T.NOISE_TOPIC), 10)[-1]
        assert t_cloud == round(float(tl.frame_t_s[frame_i]) * 1e9)
        pts = cloud_points(cloud)
        assert len(pts) > 0 and np.all(np.abs(pts[:, :2]) <= 5.0 + 1e-3)
        assert client.wait_for(lambda c: c.times, 10)[-1] == t_cloud  # the app's clock moved there
        reading = client.wait_for(lambda c: c.of(T.DISDROMETER_TOPIC), 10)[-1]
        assert reading[0] <= t * 1e9 and reading[1]["rate_mmh"] >= 0
        # moving the cursor again publishes the new moment
        t2 = float(tl.window_end_s[w + 20]) + 0.05
        _post(f"http://127.0.0.1:{port}/api/view", {"t_s": t2})
        client.wait_for(lambda c: c.of(T.ESTIMATE_TOPIC)[-1][0] == round(float(tl.window_end_s[w + 20]) * 1e9), 30)
        # with a 3D view open, the cursor moves the view and the view's frame is what Foxglove gets
        viser = ViserTestClient(viser_port)
        try:
            viser.send_camera()
            viser.wait_for(lambda m: m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == "/noise",
                           timeout_s=60)
            t3 = float(tl.window_end_s[w + 40]) + 0.02
            _post(f"http://127.0.0.1:{port}/api/view", {"t_s": t3})
            # the view's frame is what Foxglove gets. (Its estimate is not asserted here: since issue 23's
            # match rule a view whose settings differ from the model's shows none, and Foxglove follows it;
            # the estimate of the cursor's moment is asserted above, with no view open.)
            client.wait_for(lambda c: c.of(T.NOISE_TOPIC)[-1][0] == round(float(tl.window_end_s[w + 40]) * 1e9), 30)
        finally:
            viser.close()
    finally:
        if client is not None:
            client.close()
        _stop(proc)
