"""Every command that writes: destination checked before any work, no overwrite without --force,
never over its own input, one line and exit 2 for a bad destination, nothing written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cliutil import one_line_error

from app.cli import main
from rainfall_core.problem import make_problem, save_problem

SIM_ARGS = ["--segment-duration", "3", "--rates", "10", "--quiet"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("outputs")
    rng = np.random.default_rng(5)
    y = rng.gamma(1.5, 12.0, 160)
    X = np.column_stack([np.log1p(y) + rng.normal(0, 0.1, len(y)), rng.normal(size=len(y))])
    save_problem(make_problem(X[:120], y[:120], X[120:], y[120:], ["mean_count", "std_count"]), d / "problem.npz")
    assert main(["train", str(d / "problem.npz"), "--depth", "0", "--out", str(d / "model.rfm"), "--quiet"]) == 0
    return d


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _commands(d: Path, out: Path) -> dict[str, list[str]]:
    """argv of every file-writing command, writing ``out``."""
    return {
        "train": ["train", str(d / "problem.npz"), "--depth", "0", "--out", str(out), "--quiet"],
        "predict": ["predict", str(d / "model.rfm"), str(d / "problem.npz"), "--out", str(out)],
        "tune": ["tune", str(d / "problem.npz"), "--depths", "0", "--degrees", "1", "--folds", "2", "--workers", "1",
                 "--out", str(out), "--quiet"],
    }


@pytest.mark.parametrize("command", ["train", "predict", "tune"])
def test_an_existing_output_is_kept_without_force_and_replaced_with_it(files, tmp_path, capsys, command):
    out = tmp_path / "result.out"
    out.write_bytes(b"the user's file")
    line = one_line_error(capsys, _commands(files, out)[command])
    assert "exists (use --force to overwrite)" in line and str(out) in line
    assert out.read_bytes() == b"the user's file"
    assert main(_commands(files, out)[command] + ["--force"]) == 0
    capsys.readouterr()
    assert out.read_bytes() != b"the user's file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.out"]  # no temporaries left


@pytest.mark.parametrize("command,victim", [("train", "problem.npz"), ("predict", "model.rfm"),
                                            ("predict", "problem.npz"), ("tune", "problem.npz")])
def test_no_command_writes_over_its_own_input_even_with_force(files, capsys, command, victim):
    before = _snapshot(files)
    line = one_line_error(capsys, _commands(files, files / victim)[command] + ["--force"])
    assert "is also an input" in line
    assert _snapshot(files) == before


@pytest.mark.parametrize("command", ["train", "predict", "tune"])
def test_bad_destinations_are_refused_before_any_work(files, tmp_path, capsys, command):
    (tmp_path / "folder").mkdir()
    (tmp_path / "dirlink").symlink_to(tmp_path / "folder", target_is_directory=True)
    cases = {tmp_path / "folder": "is a folder", tmp_path / "dirlink": "is a folder",
             tmp_path / "missing" / "x.rfm": "does not exist",
             Path("/proc/self/x.rfm"): "cannot write in folder"}
    for out, message in cases.items():
        line = one_line_error(capsys, _commands(files, out)[command] + ["--force"])
        assert message in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dirlink", "folder"]
    assert not any((tmp_path / "folder").iterdir())


def test_features_refuses_to_replace_a_file_of_its_session(sim_session_dir, capsys):
    before = _snapshot(sim_session_dir)
    csv = sim_session_dir / "disdrometer.csv"
    line = one_line_error(capsys, ["features", str(sim_session_dir), "--out", str(csv), "--force", "--quiet"])
    assert "is also an input" in line
    assert _snapshot(sim_session_dir) == before


def test_simulate_refuses_bad_folders_and_never_follows_a_link(tmp_path, capsys):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real, target_is_directory=True)
    (tmp_path / "file").write_text("mine")
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep").write_text("mine")
    preset = "sample_configs/sim_demo.toml"
    cases = {"link": "symbolic link", "file": "exists and is not a folder", "full": "not empty",
             "missing/s": "does not exist"}
    for name, message in cases.items():
        line = one_line_error(capsys, ["simulate", preset, "--out", str(tmp_path / name), *SIM_ARGS])
        assert message in line, line
        assert "--force" not in line  # simulate has no --force
    assert (tmp_path / "link").is_symlink() and not any(real.iterdir())
    assert (tmp_path / "file").read_text() == "mine" and (full / "keep").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "full", "link", "real"]


def test_simulate_keeps_files_that_appear_in_its_output_folder(tmp_path, capsys, monkeypatch):
    """A file put into the output folder while the session is simulated survives; the run fails."""
    import rainfall_core.simulation.session as sim

    out = tmp_path / "session"
    original = sim.write_session_manifest

    def intruder(session):  # runs inside the build, just before the session is put in place
        out.mkdir(exist_ok=True)
        (out / "notes.txt").write_text("the user's notes")
        return original(session)

    monkeypatch.setattr(sim, "write_session_manifest", intruder)
    # The 3 s segments keep no ground truth: simulate warns of that first (its plan check).
    line = one_line_error(capsys, ["simulate", "sample_configs/sim_demo.toml", "--out", str(out), *SIM_ARGS],
                          warnings_before=True)
    assert "appeared" in line
    assert _snapshot(out) == {"notes.txt": b"the user's notes"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session"]


def test_experiment_force_never_removes_its_inputs(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    config = out / "exp.toml"
    config.write_text(Path("sample_configs/experiments_primary.toml").read_text())
    line = one_line_error(capsys, ["experiment", str(config), "--out", str(out), "--force", "--check"])
    assert "input" in line
    assert config.is_file()


def test_simulate_refuses_a_file_system_without_room_for_the_session(tmp_path, capsys, monkeypatch):
    import collections
    import shutil

    import rainfall_core.fileio as fileio

    usage = collections.namedtuple("usage", "total used free")
    real = shutil.disk_usage
    monkeypatch.setattr(fileio.shutil, "disk_usage", lambda p: usage(real(p).total, real(p).total, 1024 * 1024))
    line = one_line_error(capsys, ["simulate", "sample_configs/sim_demo.toml", "--out", str(tmp_path / "s"), "--quiet"])
    assert "MB needed, only 1 MB free" in line
    assert list(tmp_path.iterdir()) == []


def test_experiment_force_replaces_only_an_earlier_runs_folder(tmp_path, capsys):
    precious = tmp_path / "project"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    line = one_line_error(capsys, ["experiment", "sample_configs/experiments_primary.toml", "--out", str(precious),
                                    "--force", "--check"])
    assert "not an earlier experiment's output" in line
    assert (precious / "thesis.tex").read_text() == "years of work"
    earlier = tmp_path / "run"
    earlier.mkdir()
    (earlier / "results.json").write_text("{}")
    assert main(["experiment", "sample_configs/experiments_primary.toml", "--out", str(earlier), "--force",
                 "--check"]) == 0
