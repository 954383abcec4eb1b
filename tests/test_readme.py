"""The README is executable: every shell command of its code blocks runs, so a README line that
fails fails the suite.

Each ``bash`` block runs in a fresh folder, line by line, with small inputs the test prepares:
``SESSION_DIR`` / ``SESSION`` is the tiny simulated session of the suite, ``run1.bag`` its bag,
``my_dataset.toml`` a dataset config of it, ``PRESET.toml`` a 10 s preset, ``problem.npz`` a
problem file of the session (unless the block writes it itself), ``sample_configs/`` the
repository's. ``rainfall`` commands run in-process (``app.cli.main``) and must exit 0. A command
that serves or runs until stopped (``serve``, ``demo``, ``--stream``), needs a cluster
(``--scheduler tcp://``) or runs a study for minutes (``experiment`` without ``--check``) is
checked by its subcommand's ``--help`` instead: every option the line uses must be one the
subcommand knows. The synopsis blocks (``rainfall train PROBLEM [--config TOML] ...``) are checked
the same way, and a benchmark line (``python3 benchmarks/...``, run by hand for minutes) by the
benchmark's ``--help``. ``python`` blocks run (in the folder of their inputs).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from test_live_sources import PRESET as TINY_PRESET

from app.cli import main
from rainfall_core.dataset import DatasetConfig, resolver_for
from rainfall_core.model import MixtureOfExperts, save_model
from rainfall_core.pipeline import build_problem
from rainfall_core.problem import save_problem

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: What ``my_study.toml`` stands for: a depth sweep on the suite's session.
STUDY = """
name = "readme-study"
[session]
dir = "{session}"
[model]
depth = 1
[model.thresholds]
depth_1 = [20.0]
[[sweeps]]
name = "d"
parameter = "depth"
values = [0, 1]
"""


@dataclass(frozen=True)
class Command:
    """One command of a README code block: its text (continuation lines joined) and where."""

    text: str
    line: int
    block: int
    lang: str


def readme_blocks() -> list[tuple[str, int, str]]:
    """(language, first line number, body) of each fenced code block of the README."""
    out: list[tuple[str, int, str]] = []
    lang: str | None = None
    start = 0
    body: list[str] = []
    for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), start=1):
        if line.startswith("```"):
            if lang is None:
                lang, start, body = line[3:].strip(), n + 1, []
            else:
                out.append((lang, start, "\n".join(body)))
                lang = None
        elif lang is not None:
            body.append(line)
    return out


def shell_commands() -> list[Command]:
    """Every command of the shell blocks (``bash``, and the unlabelled synopsis blocks of
    ``rainfall``): comments dropped, continuation lines (a trailing backslash; a synopsis's
    indented lines) joined, ``a && b`` split."""
    commands = []
    for b, (lang, start, body) in enumerate(readme_blocks()):
        if lang not in ("bash", "") or (lang == "" and not body.lstrip().startswith("rainfall ")):
            continue
        logical: list[list] = []  # [first line number, text]
        for k, raw in enumerate(body.splitlines()):
            if not raw.strip() or raw.strip().startswith("#"):
                continue
            code = re.sub(r"\s+#.*$", "", raw).rstrip()
            if logical and (logical[-1][1].endswith("\\") or (lang == "" and raw[:1].isspace())):
                logical[-1][1] = logical[-1][1].rstrip("\\").rstrip() + " " + code.strip()
            else:
                logical.append([start + k, code.strip()])
        for line, text in logical:
            commands += [Command(part.strip(), line, b, lang) for part in text.split(" && ")]
    return commands


def needs_help_only(argv: list[str], cmd: Command) -> bool:
    """Whether a command is checked by ``--help`` instead of run (see the module docstring)."""
    if cmd.lang == "":  # a synopsis, not a command
        return True
    sub = argv[0]
    return (sub in ("serve", "demo") or "--stream" in argv or "--realtime" in argv
            or any(a.startswith("tcp://") for a in argv) or (sub == "experiment" and "--check" not in argv))


def help_text(sub: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as stop:
        main([sub, "--help"])
    assert stop.value.code == 0
    return out.getvalue()


def check_options(argv: list[str], cmd: Command) -> None:
    """Every ``--option`` of the line is one the subcommand's ``--help`` lists."""
    known = set(re.findall(r"--[a-z][a-z0-9-]*", help_text(argv[0])))
    used = {re.sub(r"=.*", "", a.strip("[]|,")) for a in argv if a.lstrip("[").startswith("--")}
    used |= {u for a in argv for u in re.findall(r"--[a-z][a-z0-9-]*", a)}
    unknown = sorted(used - known)
    assert not unknown, f"README.md:{cmd.line}: {cmd.text!r}: rainfall {argv[0]} has no {', '.join(unknown)}"


@pytest.fixture(scope="module")
def inputs(sim_session_dir, tmp_path_factory) -> dict[str, Path]:
    """The files the README's placeholders stand for."""
    from rainfall_core.io.session import load_session

    folder = tmp_path_factory.mktemp("readme-inputs")
    session = load_session(sim_session_dir)
    manifest = (sim_session_dir / "session.toml").read_text(encoding="utf-8")
    # A dataset config in the manifest format, elsewhere: the paths it names made absolute.
    def absolute(m: re.Match[str]) -> str:
        return f'{m.group(1)} = "{sim_session_dir / m.group(2)}"'

    manifest = re.sub(r'^(bag|csv) = "([^"]+)"', absolute, manifest, flags=re.M)
    # 15 s windows (the README's line) fit the suite's 40 s segments only without the validation ranges.
    manifest = re.sub(r"\[\[validation\]\]\n(?:[a-z_]+ = .*\n)+", "", manifest)
    (folder / "my_dataset.toml").write_text(manifest, encoding="utf-8")
    (folder / "PRESET.toml").write_text(TINY_PRESET, encoding="utf-8")  # one 10 s recording, VLP-32C
    (folder / "my_study.toml").write_text(STUDY.format(session=sim_session_dir), encoding="utf-8")
    problem = build_problem(DatasetConfig.from_session(session), progress=False)
    save_problem(problem, folder / "problem.npz")
    model = MixtureOfExperts(1, (20.0,)).fit(problem.X_train, problem.y_train, feature_names=problem.feature_names)
    save_model(model, folder / "model.rfm", extra={"dataset": resolver_for(session).default_settings().as_dict()})
    return {"SESSION_DIR": sim_session_dir, "SESSION": sim_session_dir, "run1.bag": session.recordings[0].bag,
            "my_dataset.toml": folder / "my_dataset.toml", "PRESET.toml": folder / "PRESET.toml",
            "my_study.toml": folder / "my_study.toml", "problem.npz": folder / "problem.npz",
            "model.rfm": folder / "model.rfm"}


def _argv(cmd: Command, inputs: dict[str, Path], written: set[str]) -> list[str]:
    """The line's arguments, placeholders replaced by the test's inputs (not the files the block
    writes itself)."""
    argv = shlex.split(cmd.text)
    assert argv[0] == "rainfall", cmd
    out = []
    for a in argv[1:]:
        if a in inputs and a not in written:
            a = str(inputs[a])
        elif a.startswith("sample_configs/"):
            a = str(ROOT / a)
        out.append(a)
    return out


def test_the_readme_has_the_commands_this_test_knows() -> None:
    cmds = shell_commands()
    subs = {shlex.split(c.text)[1] for c in cmds if c.text.startswith("rainfall ")}
    # Every subcommand the README documents with a code block, and the synopsis of each.
    assert {"train", "tune", "evaluate", "predict", "features", "inspect", "serve", "demo", "simulate",
            "experiment"} <= subs
    others = {c.text for c in cmds if not c.text.startswith(("rainfall ", "python3 benchmarks/"))}
    assert others == {"pip install -e '.[test]'", "python3 -m pytest -q"}, others


def test_every_readme_benchmark_line_uses_options_the_benchmark_has() -> None:
    # benchmarks run for minutes by hand: their --help must know every option the README gives
    for cmd in (c for c in shell_commands() if c.text.startswith("python3 benchmarks/")):
        argv = shlex.split(cmd.text)
        out = subprocess.run([sys.executable, str(ROOT / argv[1]), "--help"], capture_output=True, text=True,
                             timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert out.returncode == 0, f"README.md:{cmd.line}: {argv[1]} --help: {out.stderr[-300:]}"
        known = set(re.findall(r"--[a-z][a-z0-9-]*", out.stdout))
        unknown = sorted({a for a in argv[2:] if a.startswith("--")} - known)
        assert not unknown, f"README.md:{cmd.line}: {cmd.text!r}: {argv[1]} has no {', '.join(unknown)}"


def test_the_install_line_names_the_projects_extra() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert "test" in extras and {"pytest", "playwright"} <= {re.split(r"[<>=]", d)[0] for d in extras["test"]}


@pytest.mark.slow
def test_every_readme_command_runs(inputs, tmp_path, monkeypatch, capsys) -> None:
    by_block: dict[int, list[Command]] = {}
    for c in shell_commands():
        if c.text.startswith("rainfall "):  # pip, pytest and the benchmarks: the tests above
            by_block.setdefault(c.block, []).append(c)
    for block, cmds in by_block.items():
        work = tmp_path / f"block{block}"
        work.mkdir()
        monkeypatch.chdir(work)
        # the test's problem and model files, unless the block writes its own
        written: set[str] = set()
        for c in cmds:
            args = shlex.split(c.text)
            written |= {b for a, b in zip(args, args[1:]) if a == "--out"}
        for cmd in cmds:
            argv = _argv(cmd, inputs, written)
            if needs_help_only(argv, cmd):
                check_options(argv, cmd)
                continue
            code = main(argv)
            err = capsys.readouterr().err
            assert code == 0, f"README.md:{cmd.line}: {cmd.text!r} exited {code}: {err.strip()[-500:]}"


def test_the_readme_python_runs(inputs, tmp_path, monkeypatch, capsys) -> None:
    blocks = [(start, body) for lang, start, body in readme_blocks() if lang == "python"]
    assert blocks
    import shutil

    shutil.copy(inputs["problem.npz"], tmp_path / "problem.npz")
    monkeypatch.chdir(tmp_path)
    for start, body in blocks:
        exec(compile(body, f"README.md:{start}", "exec"), {})  # noqa: S102 - the README's own example
    assert "rmse" not in capsys.readouterr().err


def test_a_drifted_line_fails() -> None:
    # What the checks catch: an option the subcommand does not have, and a command that fails.
    cmd = Command("rainfall train problem.npz --out m.rfm --depht 3", 1, 0, "bash")
    with pytest.raises(AssertionError, match="rainfall train has no --depht"):
        check_options(shlex.split(cmd.text)[1:], cmd)
    assert main(["train", "missing-problem.npz", "--out", "m.rfm"]) == 2
