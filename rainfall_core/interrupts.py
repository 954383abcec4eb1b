"""Ctrl-C and SIGTERM that never land inside compiled code.

Python runs a signal handler in the main thread at the next bytecode it executes. While numba
dispatches a call to a compiled kernel it runs Python code of its own (typing the arguments,
loading the machine code from its cache, on the first call importing half of numba), and a
KeyboardInterrupt raised there is either swallowed (the interrupt is lost) or ends as
``SystemError: CPUDispatcher(...) returned a result with an exception set``. So the command
line's handler (:func:`install`) only *notes* a signal that arrives inside :func:`deferred` and
raises KeyboardInterrupt when the block ends: a compiled call is short (milliseconds; seconds on
the very first, compiling one), and the interrupt then unwinds the command as anywhere else.

Outside the command line (a library user's own handlers, the web service's worker threads)
nothing changes: :func:`deferred` only counts, and only in the main thread.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

#: The signals :func:`install` turns into KeyboardInterrupt.
SIGNALS = (signal.SIGINT, signal.SIGTERM)

_depth = 0  # how many deferred() blocks the main thread is in
_pending: int | None = None  # a signal that arrived inside one


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def on_signal(signum: int, frame: Any) -> None:
    """The handler :func:`install` sets: KeyboardInterrupt now, or when the :func:`deferred` block ends."""
    global _pending
    if _depth:
        _pending = signum
        return
    raise KeyboardInterrupt


def install(handler: Callable[[int, Any], None] = on_signal) -> dict[int, Any] | None:
    """Make SIGINT and SIGTERM call ``handler`` (default: KeyboardInterrupt, deferred out of
    compiled code). Returns the previous handlers for :func:`restore`, or None off the main thread
    (where handlers cannot be set)."""
    if not _in_main_thread():
        return None
    return {sig: signal.signal(sig, handler) for sig in SIGNALS}


def restore(previous: dict[int, Any] | None) -> None:
    """Put back the handlers :func:`install` returned."""
    for sig, handler in (previous or {}).items():
        signal.signal(sig, handler)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A block (a compiled call) that an interrupt does not enter: a SIGINT or SIGTERM arriving in
    it raises KeyboardInterrupt once it ends (under :func:`install`'s handler; main thread only)."""
    global _depth, _pending
    if not _in_main_thread():
        yield
        return
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if not _depth and _pending is not None:
            _pending = None
            raise KeyboardInterrupt

