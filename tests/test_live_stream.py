"""The streaming core gives the batch pipeline's numbers on the same frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rainfall_core import pipeline
from rainfall_core.dataset import DatasetConfig
from rainfall_core.features import compute_windows
from rainfall_core.io.bags import iter_clouds
from rainfall_core.io.session import load_session
from rainfall_core.live.stream import OnlineBackground, StreamingEstimator
from rainfall_core.preprocess import CropBox


@pytest.mark.parametrize("noise", ["label", "none"])
def test_stream_equals_batch(sim_session_dir, noise, tmp_path):
    session = load_session(sim_session_dir)
    cfg = DatasetConfig.load(sim_session_dir, noise=noise, duration_s=2.0, step_s=1.0)
    cfg = dataclasses.replace(cfg, cache_dir=tmp_path)
    rec = session.recordings[0]
    table = pipeline.frame_table(session, rec, cfg)
    batch = compute_windows(table.values, table.t_s, np.zeros(len(table.t_s)), frames_per_window=cfg.frames_per_window,
                            step_frames=cfg.step_frames)
    from rainfall_core.model import MixtureOfExperts
    rng = np.random.default_rng(0)
    model = MixtureOfExperts(depth=1, thresholds=(20.0,), max_iter=50).fit(
        batch.X[:400], rng.uniform(1, 50, min(400, len(batch.X))), feature_names=cfg.feature_names)
    est = StreamingEstimator.from_config(cfg, session.frame_rate_hz, model=model)
    topic = session.topics.cloud if noise == "label" else session.topics.noise
    frames_values, windows, times, preds = [], [], [], []
    for f in iter_clouds(rec.bag, topic):
        r = est.push(f.t_s, f.points)
        frames_values.append(r.values)
        if r.window is not None:
            windows.append(r.window)
            times.append(r.window_t_s)
            preds.append(r.posterior["prediction_mmh"])
    np.testing.assert_allclose(np.asarray(frames_values), table.values, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(windows), batch.X, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(times, batch.t_s)
    np.testing.assert_allclose(preds, model.posterior(batch.X).prediction, rtol=1e-9)


def test_online_background_learns_then_follows_the_scene():
    box = CropBox(size_m=4.0, z_min_m=-1.0, z_max_m=1.0)
    rng = np.random.default_rng(1)
    dtype = np.dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])

    def frame(with_box_at=None):
        wall = np.zeros(3000, dtype)
        wall["x"], wall["y"], wall["z"] = 1.5, rng.uniform(-1.5, 1.5, 3000), rng.uniform(-0.9, 0.9, 3000)
        rain = np.zeros(20, dtype)
        rain["x"], rain["y"], rain["z"] = rng.uniform(-1.5, 1.0, (3, 20)) * [[1], [1], [0.5]]
        parts = [wall, rain]
        if with_box_at is not None:
            b = np.zeros(600, dtype)
            b["x"], b["y"], b["z"] = -1.5, with_box_at + rng.uniform(0, 0.3, 600), rng.uniform(-0.5, 0.5, 600)
            parts.append(b)
        return np.concatenate(parts)

    bg = OnlineBackground(box, 0.1, 0.5, learn_frames=20, update_frames=30)
    assert all(bg.push(frame()) is None for _ in range(20))
    assert bg.learned
    out = bg.push(frame())
    assert len(out) <= 25 and len(out) >= 10  # the wall is gone, the rain stays
    first = len(bg.push(frame(with_box_at=0.0)))
    assert first >= 500  # a new object is not background yet
    for _ in range(60):
        bg.push(frame(with_box_at=0.0))
    assert len(bg.push(frame(with_box_at=0.0))) <= 40  # ... and becomes background as it stays


def test_a_model_whose_window_is_no_whole_number_of_frames_at_the_stream_rate_is_refused() -> None:
    from app.live.service import LiveService
    from rainfall_core.errors import ConfigError
    from rainfall_core.model import MixtureOfExperts

    extra = {"dataset": {"crop_size_m": 10.0, "duration_s": 2.6, "step_s": 1.0, "noise": "none"}}
    with pytest.raises(ConfigError, match=r"model 'm' at 4 Hz: duration_s = 2.6 s is not a whole number of frames"):
        LiveService("velodyne://127.0.0.1:0?model=VLS-128", MixtureOfExperts(1), extra, model_name="m",
                    frame_rate_hz=4.0)
