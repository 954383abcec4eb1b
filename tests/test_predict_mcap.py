"""``rainfall predict MODEL SESSION --mcap OUT.mcap``: the session's windows as estimate topics in
an MCAP file, read back with the ``mcap`` library (not the project's reader): every topic, one
message per window with the model's own numbers, the ros2msg schemas, the metadata record."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mcap.reader import make_reader

from app.cli import main
from rainfall_core.io import estimate_topics as T
from rainfall_core.io.prediction_mcap import METADATA_NAME
from rainfall_core.io.rostypes import ros2_typestore


@pytest.fixture(scope="module")
def model_file(sim_session_dir, tmp_path_factory):
    """The default model of the fixture session, saved with the dataset it was trained on."""
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.model import ModelConfig, save_model
    from rainfall_core.pipeline import build_problem

    cfg = DatasetConfig.load(sim_session_dir, crop_size_m=10.0, duration_s=5.0)
    problem = build_problem(cfg, progress=False, workers=1)
    model = ModelConfig().build().fit(problem.X_train, problem.y_train, feature_names=list(problem.feature_names))
    path = tmp_path_factory.mktemp("model") / "m.rfm"
    save_model(model, path, extra={"dataset": {"crop_size_m": 10.0, "duration_s": 5.0, "step_s": 1.0,
                                               "noise": cfg.noise.mode}})
    return path


def read_mcap(path):
    """{topic: [(log_time_ns, decoded message)]}, the schemas and the metadata records."""
    ts = ros2_typestore()
    out: dict[str, list] = {}
    schemas = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding, schema.data.decode())
            msg = _decode(ts, schema, message.data)
            out.setdefault(channel.topic, []).append((message.log_time, msg))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return out, schemas, metadata


def _decode(ts, schema, data):
    """Decode a CDR message with the definition the file carries (registered if the store lacks it)."""
    from rosbags.typesys import get_types_from_msg

    if schema.name not in ts.types:
        ts.register(get_types_from_msg(schema.data.decode().split("=" * 80)[0], schema.name))
    return ts.deserialize_cdr(data, schema.name)


def test_predict_session_writes_every_window_as_mcap(sim_session_dir, model_file, tmp_path, capsys):
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.model import load_model
    from rainfall_core.pipeline import frame_table
    from rainfall_core.timeline import recording_timeline

    out = tmp_path / "pred.mcap"
    assert main(["predict", str(model_file), str(sim_session_dir), "--mcap", str(out), "--workers", "1"]) == 0
    assert "windows of 1 recording(s)" in capsys.readouterr().out
    topics, schemas, metadata = read_mcap(out)
    assert set(topics) == {T.ESTIMATE_TOPIC, T.ERROR_TOPIC, T.GATES_TOPIC, T.EXPERTS_TOPIC, T.DISDROMETER_TOPIC,
                           T.BOXES_TOPIC}
    for topic in T.WINDOW_TOPICS:
        assert schemas[topic][:3] == (T.msgtype(topic), "ros2msg", "cdr")
    assert schemas[T.BOXES_TOPIC][0] == T.MSG_MARKER_ARRAY

    # The same windows and numbers as the inspector's timeline of the same model and settings.
    model = load_model(model_file)
    cfg = DatasetConfig.load(sim_session_dir, crop_size_m=10.0, duration_s=5.0)
    tl = recording_timeline(cfg, frame_table(cfg.session, "stationary", cfg), model)
    est = topics[T.ESTIMATE_TOPIC]
    assert len(est) == len(tl.window_t_s) > 100
    times = np.array([t for t, _ in est]) * 1e-9
    np.testing.assert_allclose(times, tl.window_end_s, atol=1e-6)
    rates = np.array([m.rate_mmh for _, m in est])
    np.testing.assert_allclose(rates, tl.posterior["prediction_mmh"], rtol=1e-12)
    np.testing.assert_allclose([m.band_hi_mmh for _, m in est], tl.posterior["band_hi_mmh"], rtol=1e-12)
    np.testing.assert_allclose([m.window_center_s for _, m in est], tl.window_t_s)
    # stamped with the sensor's time: the header stamp is the log time
    assert all(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t for t, m in est)
    target = np.array([m.target_mmh for _, m in est])
    np.testing.assert_array_equal(np.isnan(target), np.isnan(tl.target_mmh))
    err = topics[T.ERROR_TOPIC]
    np.testing.assert_allclose([m.error_prob for _, m in err], tl.posterior["error_prob"])
    assert all(m.kept == (m.error_prob < m.cutoff) for _, m in err)
    gates = topics[T.GATES_TOPIC][0][1]
    assert list(gates.thresholds_mmh) == [20.0, 10.0, 40.0] and len(gates.probabilities) == 3
    np.testing.assert_allclose(np.array([m.probabilities for _, m in topics[T.GATES_TOPIC]]),
                               tl.posterior["gate_probs"])
    experts = topics[T.EXPERTS_TOPIC]
    w = np.array([m.weights for _, m in experts])
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert list(experts[0][1].hi_mmh) == [10.0, 20.0, 40.0, 400.0]
    # the disdrometer's raw readings of the recording, the crop box once
    assert len(topics[T.DISDROMETER_TOPIC]) == len(tl.trace.t_s)
    boxes = topics[T.BOXES_TOPIC]
    assert len(boxes) == 1 and boxes[0][1].markers[0].scale.x == 10.0

    meta = metadata[METADATA_NAME]
    assert meta["weather"] == "rain" and meta["sensor"] == "vls128" and meta["session"] == "sim-fixture"
    assert math.isclose(float(meta["rate_max_mmh"]), rates.max(), abs_tol=0.01)
    assert math.isclose(float(meta["rate_min_mmh"]), rates.min(), abs_tol=0.01)
    assert len(meta["model_id"]) == 16 and meta["windows"] == str(len(est))


def test_predict_mcap_bad_input_one_line(sim_session_dir, model_file, tmp_path, capsys):
    out = tmp_path / "p.mcap"
    problem = tmp_path / "problem.npz"
    problem.write_bytes(b"not a problem")
    cases = [
        (["predict", str(model_file), str(sim_session_dir), "--out", str(tmp_path / "p.csv")], "--mcap"),
        (["predict", str(model_file), str(sim_session_dir)], "--mcap OUT.mcap"),
        (["predict", str(model_file), str(problem), "--mcap", str(out)], "needs a SESSION"),
        (["predict", str(model_file), str(sim_session_dir), "--mcap", str(tmp_path)], "folder"),
        (["predict", str(model_file), str(sim_session_dir), "--mcap", str(model_file)], "input"),
    ]
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and "Traceback" not in err[0], (argv, err)
    assert not out.exists()
