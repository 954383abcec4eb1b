"""The `rainfall` command line: dispatch to the subcommand modules in :mod:`app.commands`."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

from app.commands import COMMANDS
from rainfall_core import __version__
from rainfall_core.errors import RainfallError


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
    """Entry point of the console script; returns the process exit code.

    Exit codes: 0 done, 2 a user error (one line on stderr naming what is wrong), 130
    interrupted (Ctrl-C or SIGTERM, also while the modules of a command are still loading),
    141 the output pipe was closed.
    """
    command = None
    previous = _interrupt_on_sigterm()
    try:
        parser = build_parser()  # imports every command module: interruptible like the rest
        args = parser.parse_args(argv)
        command = args.command
        if getattr(args, "func", None) is None:
            parser.print_help(sys.stderr)
            return 2
        return int(args.func(args) or 0)
    except RainfallError as exc:
        print(f"rainfall {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rainfall{' ' + command if command else ''}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`rainfall ... | head`): stop quietly, as a process killed by
        # SIGPIPE would; point stdout at /dev/null so the interpreter's final flush cannot fail.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _interrupt_on_sigterm():
    """Make SIGTERM (kill, a CI timeout) unwind like Ctrl-C, so that partial outputs are removed
    and worker processes stopped. Returns the previous handler (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _terminate)


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
