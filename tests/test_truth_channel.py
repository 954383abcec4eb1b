"""The truth channel: a session's truth table -> the problem file's truth columns -> every score also
against the truth; stamp conventions; and, for real data, the counting noise from Parsivel particle
counts. Bad input (an unknown stamp, a truth table that does not cover the recordings, truth columns
of the wrong length) is one line naming the file and the key, exit 2, nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from synthetic_session import Spec, write_session

from app.cli import main
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError, DataError
from rainfall_core.io.session import load_session
from rainfall_core.io.truth import read_truth_csv
from rainfall_core.pipeline import build_problem
from rainfall_core.problem import load_problem, make_problem, save_problem


class Run:
    def __init__(self, code: int, out: str, err: str) -> None:
        self.code, self.out, self.err = code, out, err.strip()


def run_cli(argv: list[str]) -> Run:
    """``rainfall ARGV`` in-process: exit code, stdout and stderr."""
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return Run(code, out.getvalue(), err.getvalue())


def test_a_simulated_session_records_the_truth_and_the_problem_carries_it(sim_session_dir: Path, tmp_path) -> None:
    session = load_session(sim_session_dir)
    assert session.truth_csv is not None and session.disdrometer.stamp == "end"
    assert session.disdrometer.interval_s == 0.5
    t, lidar, post = read_truth_csv(session.truth_csv)
    assert np.all(np.diff(t) > 0) and np.all(lidar >= 0)
    np.testing.assert_allclose(lidar, post)  # the fixture has no local fluctuation at the post
    p = build_problem(DatasetConfig.from_session(session), progress=False)
    assert p.truth_train is not None and p.truth_train.shape == p.y_train.shape
    assert p.truth_val is not None and p.truth_val.shape == p.y_val.shape
    # Each window's truth is the mean over its frames of the table's lidar rate: near its target.
    assert np.corrcoef(p.truth_train, p.y_train)[0, 1] > 0.95
    out = tmp_path / "p.npz"
    save_problem(p, out)
    back = load_problem(out)
    np.testing.assert_array_equal(back.truth_train, p.truth_train)
    np.testing.assert_array_equal(back.truth_val, p.truth_val)
    csv = tmp_path / "p.csv"
    save_problem(p, csv)
    assert load_problem(csv).truth_val is not None
    np.testing.assert_allclose(np.asarray(load_problem(csv).truth_val), p.truth_val)


def test_evaluate_json_scores_against_the_truth_with_the_same_schema(sim_session_dir: Path, tmp_path) -> None:
    problem = tmp_path / "p.npz"
    model = tmp_path / "m.rfm"
    assert run_cli(["features", str(sim_session_dir), "--out", str(problem)]).code == 0
    assert run_cli(["train", str(problem), "--depth", "1", "--out", str(model), "--quiet"]).code == 0
    res = run_cli(["evaluate", str(model), str(problem), "--json"])
    assert res.code == 0
    out = json.loads(res.out)
    p = load_problem(problem)
    for split in ("train", "val"):
        truth, ref, metrics = out[split]["truth"], out[split]["reference"], out[split]["metrics"]
        assert set(truth) >= {"n", "rmse", "mae", "cutoffs"} and set(truth["cutoffs"]) == set(metrics["cutoffs"])
        y, tr = p.split(split)[1], getattr(p, f"truth_{split}")
        assert ref["source"] == "truth"
        assert ref["floor_rmse"] == pytest.approx(float(np.sqrt(np.mean((y - tr) ** 2))))
        assert ref["excess_rmse"] == pytest.approx(np.sqrt(max(metrics["rmse"] ** 2 - ref["floor_rmse"] ** 2, 0)))
    text = run_cli(["evaluate", str(model), str(problem)]).out
    assert "val vs truth" in text and "reference floor" in text


def test_problem_truth_columns_of_the_wrong_length_are_refused(tmp_path) -> None:
    X = np.zeros((4, 2))
    with pytest.raises(DataError, match="truth_train has shape"):
        make_problem(X, np.ones(4), X[:2], np.ones(2), ["a", "b"], truth_train=np.ones(3), truth_val=np.ones(2))
    with pytest.raises(DataError, match="given together"):
        make_problem(X, np.ones(4), X[:2], np.ones(2), ["a", "b"], truth_train=np.ones(4))
    bad = tmp_path / "bad.npz"
    np.savez(bad, X_train=X, y_train=np.ones(4), X_val=X[:2], y_val=np.ones(2), feature_names=np.array(["a", "b"]),
             truth_train=np.ones(5), truth_val=np.ones(2))
    res = run_cli(["train", str(bad), "--out", str(tmp_path / "m.rfm")])
    assert res.code == 2 and "truth_train" in res.err and "bad.npz" in res.err and len(res.err.splitlines()) == 1
    assert not (tmp_path / "m.rfm").exists()


def test_an_unknown_stamp_convention_is_one_line_naming_the_file_and_key(tmp_path) -> None:
    write_session(tmp_path / "s", Spec())
    manifest = tmp_path / "s" / "session.toml"
    manifest.write_text(manifest.read_text().replace('stamp = "end"', 'stamp = "middle"'))
    res = run_cli(["features", str(tmp_path / "s"), "--out", str(tmp_path / "p.npz")])
    assert res.code == 2 and "session.toml" in res.err and "stamp" in res.err and len(res.err.splitlines()) == 1
    assert not (tmp_path / "p.npz").exists()
    preset = tmp_path / "preset.toml"
    preset.write_text('[simulation]\nsensor = "vls128"\n[disdrometer]\nstamp = "later"\n'
                      '[[recordings]]\nname = "s"\nrates_mmh = [5.0]\nsegment_duration_s = 10.0\n')
    res = run_cli(["simulate", str(preset), "--out", str(tmp_path / "sim")])
    assert res.code == 2 and "preset.toml" in res.err and "stamp" in res.err
    assert not (tmp_path / "sim").exists()


def test_the_stamp_convention_moves_the_ground_truth(tmp_path) -> None:
    from rainfall_core.pipeline import kept_ranges

    session = write_session(tmp_path / "s", Spec(rates_mmh=(10.0, 40.0)))
    manifest = tmp_path / "s" / "session.toml"
    # The synthetic log reads every whole second: centred, an end-stamped reading sits half a
    # second earlier, a start-stamped one half a second later, a "mid" one where it is.
    for stamp, fraction in (("end", 0.5), ("mid", 0.0), ("start", 0.5)):
        text = manifest.read_text()
        for old in ("end", "mid", "start"):
            text = text.replace(f'stamp = "{old}"', f'stamp = "{stamp}"')
        manifest.write_text(text)
        moved = load_session(tmp_path / "s")
        ends = np.array(kept_ranges(moved, moved.recordings[0])).ravel()
        np.testing.assert_allclose(np.mod(ends, 1.0), fraction, atol=1e-6)
    assert session.disdrometer.stamp == "end"


def test_a_truth_table_that_does_not_cover_the_recordings_is_refused(sim_session_dir: Path, tmp_path) -> None:
    import shutil

    copy = tmp_path / "s"
    shutil.copytree(sim_session_dir, copy)
    truth = copy / "truth.csv"
    lines = truth.read_text().splitlines()
    truth.write_text("\n".join(lines[: len(lines) // 2]) + "\n")  # only the first half of the frames
    res = run_cli(["features", str(copy), "--out", str(tmp_path / "p.npz"), "--no-cache"])
    assert res.code == 2 and "truth.csv" in res.err and "[truth] csv" in res.err and "do not cover" in res.err
    assert len(res.err.splitlines()) == 1 and not (tmp_path / "p.npz").exists()
    (copy / "session.toml").write_text((copy / "session.toml").read_text().replace('csv = "truth.csv"',
                                                                                     'csv = "none.csv"'))
    with pytest.raises(ConfigError, match=r"\[truth\]: csv file 'none.csv' not found"):
        load_session(copy)


def test_parsivel_particle_counts_give_the_counting_noise_of_real_data(tmp_path) -> None:
    from rainfall_core.io.parsivel import format_telegram
    from rainfall_core.preprocess.counting_noise import reading_noise_sd

    write_session(tmp_path / "s", Spec(rates_mmh=(10.0, 40.0), segment_s=60.0))
    t, r = np.loadtxt(tmp_path / "s" / "disdrometer.csv", delimiter=",", skiprows=1, unpack=True)
    # Telegrams report whole seconds: the synthetic log's readings are 1 s apart on whole seconds.
    n = np.maximum(np.round(20.0 * r), 1).astype(int)  # particles: more drops in heavier rain
    (tmp_path / "s" / "parsivel.log").write_text("".join(format_telegram(float(a), float(b), particles=int(k))
                                                       for a, b, k in zip(t, r, n)))
    manifest = tmp_path / "s" / "session.toml"
    manifest.write_text(manifest.read_text().replace('csv = "disdrometer.csv"', 'csv = "parsivel.log"'))
    p = build_problem(DatasetConfig.from_session(load_session(tmp_path / "s"), cache=False), progress=False)
    assert p.truth_train is None and p.target_noise_train is not None and p.target_noise_val is not None
    assert np.all(p.target_noise_train > 0)
    # The reading's noise: rate x sqrt(E[D^6]) / E[D^3] / sqrt(n); fewer drops, more noise.
    sd = reading_noise_sd(np.array([10.0, 10.0]), np.array([100, 400]))
    assert sd[0] == pytest.approx(2 * sd[1]) and 0.05 < sd[1] / 10.0 < 0.2
    # The window's noise is smaller than a reading's: the filter and the window average readings.
    rel = p.target_noise_train / p.y_train
    assert np.median(rel) < np.median(reading_noise_sd(r, n) / r)
    from rainfall_core.evaluation import reference_scores

    ref = reference_scores(p.y_train, p.y_train + 1.0, np.zeros(len(p.y_train)), cutoffs=(0.25,),
                           target_noise=p.target_noise_train)
    assert ref["reference"]["source"] == "counting_noise" and "truth" not in ref
    assert ref["reference"]["floor_rmse"] == pytest.approx(float(np.sqrt(np.mean(p.target_noise_train ** 2))))


def test_the_inspector_scores_its_models_against_the_truth_too(trained_state) -> None:
    from fastapi.testclient import TestClient

    from app.server import create_app

    with TestClient(create_app(trained_state, viser_port=8765)) as client:
        models = client.get("/api/models").json()
        m = next(x for x in models if x["active"])
        metrics = client.get(f"/api/models/{m['id']}/metrics").json()
    # The simulated session records the true rate: every split is also scored against it, and the
    # listing the page's models table reads carries the truth block and the floor.
    assert set(metrics["val"]) == {"metrics", "retention", "calibration", "truth", "reference"}
    assert m["truth"]["val"] == metrics["val"]["truth"] and m["reference"]["val"]["source"] == "truth"
    assert m["reference"]["val"]["floor_rmse"] >= 0 and m["truth"]["val"]["n"] == m["metrics"]["val"]["n"]


def test_session_facts_are_read_from_the_files_of_a_session(sim_session_dir: Path) -> None:
    from rainfall_core.simulation.groundtruth_stats import session_facts

    facts = session_facts(sim_session_dir)
    assert sorted(facts) == [5.0, 15.0, 30.0, 50.0]
    for rate, f in facts.items():
        # The fixture's rain is calm (2 % fluctuation): each segment keeps its set point, and the
        # window targets stay close to the truth.
        assert f["segments"] == 1 and abs(f["setpoint_mean_mmh"] / rate - 1.0) < 0.05
        assert 0.0 <= f["floor_mmh"] < 0.1 * rate + 1.0 and f["trace_change_mmh"] >= 0.0
