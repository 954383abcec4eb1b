"""Helpers for tests that run the `rainfall` command line in-process."""

from __future__ import annotations

from app.cli import main


def one_line_error(capsys, argv: list[str]) -> str:
    """Run ``rainfall ARGV``; assert exit 2 and exactly one stderr line without a traceback; return it."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]
