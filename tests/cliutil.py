"""Helpers for tests that run the `rainfall` command line in-process."""

from __future__ import annotations

from app.cli import main


def one_line_error(capsys, argv: list[str], *, warnings_before: bool = False) -> str:
    """Run ``rainfall ARGV``; assert exit 2 and exactly one stderr line without a traceback; return it.

    ``warnings_before``: the run may print ``rainfall CMD: warning: ...`` lines before it fails
    (e.g. simulate's check of a session plan with tiny segments); the error is still one line."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if warnings_before:
        while len(lines) > 1 and ": warning: " in lines[0]:
            lines.pop(0)
    assert len(lines) == 1, err
    return lines[0]
