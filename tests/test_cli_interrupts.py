"""Ctrl-C / SIGTERM at any moment of `rainfall features` and `rainfall simulate`, module loading
included: one line "interrupted", exit 130, no traceback, no output, no temporaries, no process left."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The console script's way of running main (`rainfall = app.cli:main`).
LAUNCH = "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"


def _interrupt(argv: list[str], delay_s: float, sig: int, cache: Path) -> tuple[int, str, list[str]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), LIDAR_RAINFALL_CACHE=str(cache))
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, start_new_session=True, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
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
