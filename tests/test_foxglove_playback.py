"""``rainfall serve SESSION --foxglove PORT``: the inspector's time cursor (``POST /api/view``)
drives what a Foxglove client gets: the frame's noise cloud at that moment, the estimate of the
newest window complete then (the timeline's own numbers), the disdrometer and the app's clock; with
a 3D view whose settings differ from the model's, no estimate but the status saying why (as the
page says), and the view's estimate once a model trained with its settings is active."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_probe import FoxgloveTestClient, cloud_points
from helpers import free_port, get_json, post_json, start_cli, stop_cli, wait_port, wait_until
from test_predict_mcap import model_file  # noqa: F401  (fixture)
from viser_probe import ViserTestClient

from rainfall_core.io import estimate_topics as T

pytestmark = pytest.mark.slow


def _status_at(client: FoxgloveTestClient, stamp_ns: int) -> dict:
    """The estimate status Foxglove got for the moment ``stamp_ns`` (published after its estimate)."""
    return client.wait_for(lambda c: [m for t, m in c.of(T.STATUS_TOPIC) if t == stamp_ns], 60)[-1]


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
    base = f"http://127.0.0.1:{port}"
    proc = start_cli(["serve", str(sim_session_dir), "--model", str(model_file), "--port", str(port),
                   "--viser-port", str(viser_port), "--foxglove", str(fox)])
    client = None
    try:
        wait_port(proc, fox)
        wait_port(proc, port)
        client = FoxgloveTestClient(fox)
        client.wait_for(lambda c: len(c.channels) >= 7, 30)
        post_json(f"{base}/api/view", {"t_s": t, "recording": "stationary"})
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
        post_json(f"{base}/api/view", {"t_s": t2})
        client.wait_for(lambda c: c.of(T.ESTIMATE_TOPIC)[-1][0] == round(float(tl.window_end_s[w + 20]) * 1e9), 30)
        # with a 3D view open, the cursor moves the view and Foxglove says what the view (and the page)
        # says. The view opens with the session's settings (10 s windows), the model was trained on 5 s
        # windows: no estimate, but the status naming the difference, as the page's note does
        viser = ViserTestClient(viser_port)
        try:
            viser.send_camera()
            viser.wait_for_points(timeout_s=60, min_points=0)
            t3 = float(tl.window_end_s[w + 40]) + 0.02
            stamp3 = round(float(tl.window_end_s[w + 40]) * 1e9)  # the frame nearest t3
            n_estimates = len(client.of(T.ESTIMATE_TOPIC))
            post_json(f"{base}/api/view", {"t_s": t3})
            status = _status_at(client, stamp3)
            assert client.of(T.NOISE_TOPIC)[-1][0] == stamp3  # the view's frame
            page = get_json(f"{base}/api/view")["primary"]
            assert page["match"]["ok"] is False and page["estimate"]["prediction_mmh"] is None
            assert status["has_estimate"] is False and "window duration" in status["differing"]
            assert status["reason"] == page["estimate"]["mismatch"] and "5 s windows" in status["reason"]
            assert client.of(T.ESTIMATE_TOPIC)[n_estimates:] == []  # no estimate at that stamp, nor any other
            # a model trained with the view's settings becomes active: the view matches it, and Foxglove
            # gets the estimate of the view's moment, the page's number
            job = post_json(f"{base}/api/models/active/retrain", {"name": "10 s windows"})
            wait_until(lambda: get_json(f"{base}/api/jobs/{job['id']}")["status"] == "done", 240, "the retraining")
            wait_until(lambda: get_json(f"{base}/api/view")["primary"]["match"]["ok"], 120, "the view's match")
            t4 = float(tl.window_end_s[w - 10]) + 0.02
            stamp4 = round(float(tl.window_end_s[w - 10]) * 1e9)
            post_json(f"{base}/api/view", {"t_s": t4})
            status = _status_at(client, stamp4)
            assert status["has_estimate"] is True and status["reason"] == "" and status["differing"] == []
            view = get_json(f"{base}/api/view")["primary"]
            page = view["estimate"]
            est = client.of(T.ESTIMATE_TOPIC)[-1]
            assert est[0] == round(page["window_end_s"] * 1e9) and page["window_end_s"] <= t4
            assert est[1]["rate_mmh"] == pytest.approx(page["prediction_mmh"], rel=1e-12)
            assert est[1]["window_duration_s"] == view["settings"]["duration_s"] != 5.0
        finally:
            viser.close()
    finally:
        if client is not None:
            client.close()
        stop_cli(proc)
