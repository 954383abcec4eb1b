"""Ctrl-C / SIGTERM at any moment of `rainfall features` and `rainfall simulate`, module loading
and compiled kernels included: one line "interrupted", exit 130, no traceback, no output, no
temporaries, no process left; after the output is written, the same line and exit, the output kept."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Runs the console script as pyproject.toml names it (`rainfall = "app.cli:..."`), after ``PREPARE``.
LAUNCH = """
import sys, tomllib
from importlib import import_module
{prepare}
module, function = tomllib.load(open("pyproject.toml", "rb"))["project"]["scripts"]["rainfall"].split(":")
sys.exit(getattr(import_module(module), function)())
"""
#: A launcher hook: the signal arrives inside numba's dispatch of the first compiled MST call, where
#: it used to end the run as "SystemError: CPUDispatcher(<function _prim>) returned a result with an
#: exception set" (numba unpickles the kernel's constants from C code there, which drops the
#: KeyboardInterrupt of a Python handler, or loses it).
IN_KERNEL = """
import os, signal, sys
import rainfall_core.features.mst as mst
def _signal_inside(frame, event, arg):
    if event == "call" and frame.f_code.co_name == "_numba_unpickle":
        sys.setprofile(None)
        print("SIGNALLED", flush=True)
        os.kill(os.getpid(), signal.{sig})
def _announce(dispatcher):
    def call(*args):
        sys.setprofile(_signal_inside)
        try:
            return dispatcher(*args)
        finally:
            sys.setprofile(None)
    return call
mst._prim, mst._boruvka = _announce(mst._prim), _announce(mst._boruvka)
"""


def _launch(argv: list[str], cache: Path, prepare: str = "", **env_vars: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), LIDAR_RAINFALL_CACHE=str(cache), **env_vars)
    return subprocess.Popen([sys.executable, "-c", LAUNCH.format(prepare=prepare), *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _interrupt(argv: list[str], delay_s: float, sig: int, cache: Path, *, prepare: str = "",
               after: str | None = None, **env_vars: str) -> tuple[int, str, list[str]]:
    """Run ``rainfall ARGV``, send ``sig`` to its process group ``delay_s`` after it starts (or
    after it prints the line ``after`` on stdout); (exit code, stderr, processes left)."""
    proc = _launch(argv, cache, prepare, **env_vars)
    if after is not None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.strip() == after:
                break
    time.sleep(delay_s)
    try:
        os.killpg(proc.pid, sig)  # as a terminal does: the whole process group
    except ProcessLookupError:
        pass
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    left = []
    for _ in range(50):  # workers are gone within a few seconds; zombies (no reaping init) do not count
        out = subprocess.run(["ps", "-o", "pid=,stat=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
        left = [ln for ln in out.splitlines() if ln.split() and not ln.split()[1].startswith("Z")]
        if not left:
            break
        time.sleep(0.1)
    return proc.returncode, err, left


def _check(code: int, err: str, left: list[str], out_dir: Path) -> None:
    if code == 0:  # finished before the signal: a complete output, nothing else
        return
    # 130 from main; -SIGINT when CPython re-raises a KeyboardInterrupt that arrived inside an
    # exec() during module import at exit (a shell shows 130 for both).
    assert code in (130, -signal.SIGINT), err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1].endswith("interrupted"), err
    assert left == [], left
    assert sorted(p.name for p in out_dir.iterdir()) == [], "a partial output or temporary was left"


@pytest.mark.parametrize("delay_s", [0.3, 2.0])
def test_interrupting_features_with_workers(sim_session_dir, tmp_path, delay_s):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, err, left = _interrupt(["features", str(sim_session_dir), "--out", str(out_dir / "p.npz"), "--workers", "2",
                                  "--no-cache", "--quiet"], delay_s, signal.SIGINT, tmp_path / "cache")
    if code == 0:
        assert sorted(p.name for p in out_dir.iterdir()) == ["p.npz"]
    _check(code, err, left, out_dir)


@pytest.mark.parametrize("delay_s,sig", [(0.3, signal.SIGINT), (2.0, signal.SIGTERM)])
def test_interrupting_simulate(tmp_path, delay_s, sig):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code, err, left = _interrupt(["simulate", "sample_configs/sim_demo.toml", "--out", str(out_dir / "s"), "--quiet"],
                                 delay_s, sig, tmp_path / "cache")
    assert code != 0, "the demo preset takes longer than the delay"
    _check(code, err, left, out_dir)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_interrupting_the_compiled_mst(sim_session_dir, tmp_path, sig):
    """The signal arrives while numba dispatches the first MST call: the run ends when the compiled
    call returns, with the one line and exit 130."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    proc = _launch(["features", str(sim_session_dir), "--out", str(out_dir / "p.npz"), "--workers", "1", "--no-cache",
                    "--quiet"], tmp_path / "cache", IN_KERNEL.format(sig=sig))
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert "SIGNALLED" in out, "the hook found no _numba_unpickle call to signal in (numba changed?): " + err
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["rainfall features: interrupted"], err
    assert sorted(p.name for p in out_dir.iterdir()) == [], "a partial output or temporary was left"


AFTER_MAIN = """
import os, signal, atexit, app.cli
_main = app.cli.main
def main(*args, **kwargs):
    code = _main(*args, **kwargs)
    {when}
    return code
app.cli.main = main
"""


@pytest.mark.parametrize("when", [
    "os.kill(os.getpid(), signal.SIGINT)",  # the command returned, its output written
    "atexit.register(os.kill, os.getpid(), signal.SIGTERM)",  # during the interpreter's shutdown
])
def test_an_interrupt_after_the_output_is_written_keeps_it(tmp_path, when, rng):
    import numpy as np

    from rainfall_core.problem import make_problem, save_problem

    y = rng.uniform(1.0, 60.0, 120)
    X = np.column_stack([30 * y + rng.normal(0, 5, 120), rng.normal(0, 1, 120)])
    problem = tmp_path / "p.npz"
    save_problem(make_problem(X[:100], y[:100], X[100:], y[100:], ["a", "b"]), problem)
    model = tmp_path / "m.rfm"
    proc = _launch(["train", str(problem), "--out", str(model), "--quiet"], tmp_path / "cache",
                   AFTER_MAIN.format(when=when))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["rainfall train: interrupted"], err
    assert "wrote" in out
    from rainfall_core.model import load_model

    assert load_model(model).depth == 2  # the work done before the signal is kept
