"""`rainfall experiment`: bad input gives one line and exit 2, before any long work."""

from __future__ import annotations

import textwrap

from app.cli import main


def write_config(tmp_path, session_block: str, sweeps: str = "") -> str:
    (tmp_path / "preset.toml").write_text("# placeholder preset file\n")
    text = textwrap.dedent(f"""
        name = "cli"
        {session_block}
        [model]
        depth = 1
        [model.thresholds]
        depth_1 = [20.0]
        """) + (sweeps or '[[sweeps]]\nname = "d"\nparameter = "depth"\nvalues = [0, 1]\n')
    p = tmp_path / "exp.toml"
    p.write_text(text)
    return str(p)


def test_missing_session_is_one_line_exit_2(tmp_path, capsys):
    cfg = write_config(tmp_path, '[session]\ndir = "nowhere"\n')
    code = main(["experiment", cfg, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "rainfall experiment: error:" in err and "session directory 'nowhere' not found" in err
    assert not (tmp_path / "out").exists()


def test_unknown_parameter_is_reported(tmp_path, capsys):
    cfg = write_config(tmp_path, '[session]\npreset = "preset.toml"\nseed = 1\n',
                       '[[sweeps]]\nname = "d"\nparameter = "gate_count"\nvalues = [1]\n')
    assert main(["experiment", cfg, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "unknown parameter 'gate_count'" in err


def test_occupied_output_folder_is_refused_first(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    cfg = write_config(tmp_path, '[session]\ndir = "nowhere"\n')
    assert main(["experiment", cfg, "--out", str(out)]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"


def test_missing_config_file(tmp_path, capsys):
    assert main(["experiment", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "config file not found" in capsys.readouterr().err
