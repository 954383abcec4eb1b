"""Progress reports of long library work to a callback (the inspector's bars), beside tqdm on
stderr (the command line).

Functions that take ``progress`` accept ``True`` (a tqdm bar on stderr), ``False`` (nothing) or a
:data:`ProgressFn` ``progress(done, total, stage)``: ``done`` of ``total`` units (frames read) so
far, ``stage`` what runs (``features``, ``background``). :class:`FrameCounter` turns per-frame
ticks into such calls, at most every :data:`REPORT_INTERVAL_S` (and once at the end), and sums
several passes (recordings, the background pass and the feature pass) into one total.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

__all__ = ["ProgressArg", "ProgressFn", "FrameCounter", "REPORT_INTERVAL_S", "counter_of"]

ProgressFn = Callable[[int, int, str], None]
#: Most often a counter calls its callback (s).
REPORT_INTERVAL_S = 0.25

T = TypeVar("T")


class FrameCounter:
    """Counts units of work done out of ``total`` and reports them to ``callback``.

    Args:
        callback: ``progress(done, total, stage)``.
        total: units of the whole job (0: unknown yet; :meth:`add_total` raises it).
    """

    def __init__(self, callback: ProgressFn, total: int = 0) -> None:
        self.callback = callback
        self.total = int(total)
        self.done = 0
        self.stage = ""
        self._last = 0.0

    def add_total(self, n: int) -> None:
        self.total += int(n)

    def tick(self, n: int = 1, stage: str | None = None, *, force: bool = False) -> None:
        self.done += int(n)
        if stage is not None:
            self.stage = stage
        now = time.monotonic()
        if force or now - self._last >= REPORT_INTERVAL_S:
            self._last = now
            self.callback(self.done, max(self.total, self.done), self.stage)

    def wrap(self, items: Iterable[T], stage: str) -> Iterator[T]:
        """``items``, counting one unit per item under ``stage`` (reported at the end too)."""
        self.stage = stage
        self.tick(0, force=True)
        for item in items:
            yield item
            self.tick()
        self.tick(0, force=True)


#: What a ``progress`` argument may be: a tqdm bar or nothing (bool), a callback, a counter.
ProgressArg = bool | ProgressFn | FrameCounter


def counter_of(progress: Any) -> FrameCounter | None:
    """The :class:`FrameCounter` of a ``progress`` argument: itself, a new one around a callable,
    or None for ``True`` / ``False`` (tqdm or nothing)."""
    if isinstance(progress, FrameCounter):
        return progress
    if callable(progress) and not isinstance(progress, bool):
        return FrameCounter(progress)
    return None
