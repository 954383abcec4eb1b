"""Session checks (rainfall_core.session_checks): segments, kept parts, windows per split as the
problem will get them, warnings for an empty split, errors naming the file given, `inspect`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError
from rainfall_core.io.session import load_session
from rainfall_core.pipeline import build_problem
from rainfall_core.session_checks import check_session

REPO = Path(__file__).resolve().parents[1]


def _dataset_copy(src: Path, dst: Path, name: str, edit) -> Path:
    """A dataset TOML called ``name`` over the bags and log of ``src`` (linked), manifest edited."""
    dst.mkdir()
    for item in ("bags", "disdrometer.csv", "truth.csv"):
        (dst / item).symlink_to((src / item).resolve())
    path = dst / name
    path.write_text(edit((src / "session.toml").read_text()))
    return path


def test_windows_per_split_are_those_of_the_problem(sim_session_dir) -> None:
    cfg = DatasetConfig.load(sim_session_dir)
    check = check_session(cfg)
    problem = build_problem(cfg, progress=False, workers=1)
    assert check.windows == {"train": len(problem.y_train), "val": len(problem.y_val)}
    assert check.warnings == ()
    rec = check.recordings[0]
    assert [s.nominal_rate_mmh for s in rec.segments] == [5.0, 15.0, 30.0, 50.0]
    for seg in rec.segments:  # the trim keeps the inside of each segment
        assert seg.kept_s is not None and seg.start_s < seg.kept_s[0] < seg.kept_s[1] < seg.end_s
    assert len(rec.validation) == 4


def test_a_validation_range_in_the_trim_warns_and_names_the_file_given(sim_session_dir, tmp_path, capsys) -> None:
    session = load_session(sim_session_dir)
    first = session.segments[0]

    def move_validation_into_the_trim(text: str) -> str:
        # the first validation range: the first 3 s of its segment (the trim drops 5 s there)
        v = session.validation[0]
        return (text.replace(repr(v.start_s), repr(first.start_s + 0.5))
                .replace(repr(v.end_s), repr(first.start_s + 3.0)))

    path = _dataset_copy(sim_session_dir, tmp_path / "d", "rain-hall.toml", move_validation_into_the_trim)
    check = check_session(DatasetConfig.load(path))
    trimmed = [w for w in check.warnings if "lies in the ground-truth trim" in w]
    assert len(trimmed) == 1 and str(path) in trimmed[0] and "session.toml" not in trimmed[0]
    base = check_session(DatasetConfig.load(sim_session_dir))
    assert 0 < check.windows["val"] < base.windows["val"]

    assert main(["inspect", str(path.parent)]) == 2  # a folder without session.toml: not a session
    capsys.readouterr()

    # Every validation range in the trim: the validation split is empty, and `features` says so first.
    def all_into_the_trim(text: str) -> str:
        for v, s in zip(session.validation, session.segments):
            text = text.replace(repr(v.start_s), repr(s.start_s + 0.5)).replace(repr(v.end_s), repr(s.start_s + 3.0))
        return text

    path2 = _dataset_copy(sim_session_dir, tmp_path / "e", "all-trimmed.toml", all_into_the_trim)
    check = check_session(DatasetConfig.load(path2))
    assert check.windows["val"] == 0
    assert any("the validation split is empty" in w and str(path2) in w for w in check.warnings)
    main(["features", str(path2), "--out", str(tmp_path / "p.npz"), "--quiet"])
    err = capsys.readouterr().err
    assert "warning:" in err and "validation split is empty" in err and "all-trimmed.toml" in err


def test_errors_of_a_dataset_toml_name_that_file(sim_session_dir, tmp_path) -> None:
    path = _dataset_copy(sim_session_dir, tmp_path / "d", "my-dataset.toml",
                         lambda t: t.replace("[features]", "[features]\ncrop_size_m = -3.0"))
    with pytest.raises(ConfigError, match=re.escape(str(path)) + r".*\[features\].*crop_size_m"):
        DatasetConfig.load(path)
    session = load_session(path)
    with pytest.raises(ConfigError, match="my-dataset.toml: no recording named 'nope'"):
        session.recording("nope")


def test_inspect_session_lists_segments_kept_parts_and_windows(sim_session_dir, capsys) -> None:
    import json

    assert main(["inspect", str(sim_session_dir)]) == 0
    out = capsys.readouterr().out
    assert "segment stationary-5" in out and "kept" in out and "validation stationary-5-validation" in out
    m = re.search(r"total: (\d+) training and (\d+) validation windows", out)
    check = check_session(DatasetConfig.load(sim_session_dir))
    assert m and (int(m[1]), int(m[2])) == (check.windows["train"], check.windows["val"])
    assert main(["inspect", str(sim_session_dir), "--json", "--duration", "5"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["checks"]["duration_s"] == 5.0 and data["checks"]["windows"]["val"] > check.windows["val"]


def test_inspect_json_into_a_closed_pipe_ends_quietly(sim_session_dir) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(f"{sys.executable} -m app.cli inspect {sim_session_dir} --json | head -c 20",
                          shell=True, env=env, capture_output=True, text=True, timeout=120,
                          executable="/bin/bash")
    assert proc.stdout.startswith("{")
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr


def test_the_vehicle_is_declared_by_the_simulator_and_round_trips(sim_session_dir, tmp_path) -> None:
    from rainfall_core.io.session import manifest_text

    session = load_session(sim_session_dir)
    v = session.vehicle
    assert v is not None and v.box_max_m[2] < 0 < v.box_max_m[0]  # below the roof-mounted sensor
    assert "[vehicle]" in manifest_text(session)
    path = _dataset_copy(sim_session_dir, tmp_path / "d", "session.toml",
                         lambda t: t.replace("box_min_m = [", "box_min_m = [9.0, 9.0, 9.0]\n#"))
    with pytest.raises(ConfigError, match=r"\[vehicle\].*each minimum below its maximum"):
        load_session(path)


def test_the_api_serves_the_checks(sim_session_dir) -> None:
    from fastapi.testclient import TestClient

    from app.server import create_app
    from app.state import InspectorState

    state = InspectorState([load_session(sim_session_dir)])
    try:
        client = TestClient(create_app(state))
        body = client.get("/api/sessions/sim-fixture/checks").json()
        expect = check_session(DatasetConfig.load(sim_session_dir))
        assert body["windows"] == expect.windows and body["warnings"] == []
        assert body["recordings"][0]["segments"][0]["kept_s"] is not None
        assert client.get("/api/sessions/nope/checks").status_code == 404
    finally:
        state.close()
