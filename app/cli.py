"""The `rainfall` command line: dispatch to the subcommand modules in :mod:`app.commands`.

:func:`entry` is the console script (and ``python3 -m app.cli``); :func:`main` runs one command
and returns its exit code (the tests call it in-process).
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import signal
import sys
from typing import NoReturn

from app.commands import COMMANDS
from rainfall_core import __version__, interrupts
from rainfall_core.errors import RainfallError
from rainfall_core.fileio import WRITE_ERRNOS

#: Exit codes (README "What is guaranteed").
EXIT_USER_ERROR, EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 2, 130, 141

_command: str | None = None  # the command being run, for the "interrupted" line of a late signal
_exit_code = 0  # what entry() exits with once the interpreter's own shutdown steps have run


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand that is installed."""
    parser = argparse.ArgumentParser(
        prog="rainfall",
        description="Rainfall rate with a calibrated uncertainty from automotive lidar.",
    )
    parser.add_argument("--version", action="version", version=f"lidar-rainfall {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"app.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"app.commands.{name}":
                continue  # command not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the process exit code.

    Exit codes: 0 done, 2 a user error (one line on stderr naming what is wrong), 130
    interrupted (Ctrl-C or SIGTERM, also while the modules of a command are still loading or a
    compiled kernel runs: see :mod:`rainfall_core.interrupts`), 141 the output pipe was closed.
    """
    global _command
    command = None
    previous = interrupts.install()  # SIGINT and SIGTERM unwind as KeyboardInterrupt (outputs removed, workers stopped)
    try:
        parser = build_parser()  # imports every command module: interruptible like the rest
        args = parser.parse_args(argv)
        command = _command = args.command
        if getattr(args, "func", None) is None:
            parser.print_help(sys.stderr)
            return EXIT_USER_ERROR
        return int(args.func(args) or 0)
    except RainfallError as exc:
        print(f"rainfall {command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        return _interrupted(command)
    except BrokenPipeError:
        # The reader went away (`rainfall ... | head`): stop quietly, as a process killed by
        # SIGPIPE would; point stdout at /dev/null so the interpreter's final flush cannot fail.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        if exc.errno not in WRITE_ERRNOS:  # the machine's state (a full disk anywhere), not a bug
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"rainfall {command}: error: {where}{exc.strerror or exc}; nothing was written", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as exc:
        if _from_interrupt(exc):  # a KeyboardInterrupt that C code turned into another error
            return _interrupted(command)
        raise
    finally:
        interrupts.restore(previous)


def _interrupted(command: str | None) -> int:
    print(f"rainfall{' ' + command if command else ''}: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


def _from_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among the causes of ``exc`` (e.g. ``SystemError: ... returned a
    result with an exception set`` from a C extension that a signal interrupted)."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


def entry() -> NoReturn:
    """The console script: :func:`main`, then an exit that no late signal turns into a traceback.

    A Ctrl-C or SIGTERM after the command finished (its outputs written) still ends with the one
    "interrupted" line and exit 130, and the outputs stay. The interpreter's own teardown (after
    the exit hooks; about a second with numba and numpy loaded) is skipped: nothing of ours is left
    to clean up by then, and a signal there would kill the process without a word.
    """
    global _exit_code
    atexit.register(_exit_now)  # registered first: runs after every exit hook the command's modules add
    interrupts.install(_late_interrupt)  # main() puts its own in place while it runs, and this one back
    _exit_code = 1  # what an uncaught exception (a bug: its traceback is printed) exits with
    try:
        _exit_code = main(sys.argv[1:])
    except SystemExit as exc:  # argparse's --help, --version and usage errors
        _exit_code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        raise
    sys.exit(_exit_code)


def _late_interrupt(signum: int, frame: object) -> None:
    _flush()
    _interrupted(_command)
    _flush()
    os._exit(EXIT_INTERRUPTED)


def _exit_now() -> None:
    code = _exit_code
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_BLOCK, set(interrupts.SIGNALS))
        if set(interrupts.SIGNALS) & signal.sigpending():
            _flush()
            _interrupted(_command)
            code = EXIT_INTERRUPTED
    _flush()
    os._exit(code)


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say there
            pass


if __name__ == "__main__":
    entry()
