"""Every ``rainfall CMD --help`` is plain words (no reST markup), and every example it shows is a
command the CLI accepts; a ``simulate`` example makes a session whose ground truth leaves both a
training and a validation split (what ``rainfall features``, ``inspect`` and ``serve`` need: the
former pcap example's 5 s segments left none), checked on the session's plan before any frame."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from app.cli import build_parser
from app.commands import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
MARKUP = ("``", ":mod:", ":func:", ":class:", ":meth:", "::", "`")


def _help(command: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    return out.getvalue()


def _examples(text: str) -> list[list[str]]:
    """The example command lines of a help text (``rainfall ...``, up to a double-space comment)."""
    lines = []
    for line in text.splitlines():
        m = re.match(r"\s+(?:then: )?(rainfall \S.*)$", line)
        if m:
            for part in m.group(1).split("; "):
                part = re.split(r"\s{2,}|, or ", part)[0].strip()
                if part.startswith("rainfall "):
                    lines.append(shlex.split(part)[1:])
    return lines


@pytest.mark.parametrize("command", COMMANDS)
def test_help_is_plain_words_and_its_examples_parse(command: str) -> None:
    text = _help(command)
    for mark in MARKUP:
        assert mark not in text, f"rainfall {command} --help shows {mark!r}"
    for argv in _examples(text):
        build_parser().parse_args(argv)  # argparse exits on a bad example


def test_every_simulate_example_makes_a_session_with_both_splits() -> None:
    from rainfall_core.simulation import load_preset, parse_rates
    from rainfall_core.simulation.preflight import planned_check

    examples = [a for a in _examples(_help("simulate")) if a[0] == "simulate" and "--out" in a]
    assert len(examples) >= 4 and any("--format" in a for a in examples)
    for argv in examples:
        args = build_parser().parse_args(argv)
        preset = load_preset(ROOT / args.preset).with_overrides(
            segment_duration_s=None if args.segment_duration is None else float(args.segment_duration),
            rates_mmh=None if args.rates is None else parse_rates(args.rates),
            seed=None if args.seed is None else int(args.seed))
        check = planned_check(preset)
        assert check.windows["train"] > 0 and check.windows["val"] > 0, (argv, check.warnings)


def test_simulate_says_before_writing_that_short_segments_keep_no_ground_truth(tmp_path, capsys) -> None:
    """The issue's example (5 s segments of the demo) is said at once; the session is still
    written (a replay for the live mode needs no ground truth) and the next step says so."""
    from app.cli import main

    preset = tmp_path / "short.toml"
    preset.write_text((ROOT / "tests" / "conftest.py").read_text().split('SIM_FIXTURE_PRESET = """')[1]
                      .split('"""')[0].replace("segment_duration_s = 50.0", "segment_duration_s = 3.0"))
    assert main(["simulate", str(preset), "--out", str(tmp_path / "s"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "would keep no ground truth" in err and "needs more than 10 s" in err
    assert "no training or validation windows" in err and "rainfall features" in err
