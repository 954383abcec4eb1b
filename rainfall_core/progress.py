"""Progress reports of long library work to a callback (the inspector's bars), beside tqdm on
stderr (the command line).

Functions that take ``progress`` accept ``True`` (a tqdm bar on stderr), ``False`` (nothing) or a
:data:`ProgressFn` ``progress(done, total, stage)``: ``done`` of ``total`` units (frames read) so
far, ``stage`` what runs (``features``, ``background``). :class:`FrameCounter` turns per-frame
ticks into such calls, at most every :data:`REPORT_INTERVAL_S` (and once at the end), and sums
several passes (recordings, the background pass and the feature pass) into one total.
:func:`iter_progress` and :func:`chunk_bar` give a loop either kind of report.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

__all__ = ["ProgressArg", "ProgressFn", "FrameCounter", "REPORT_INTERVAL_S", "counter_of", "iter_progress",
           "chunk_bar"]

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


def iter_progress(it: Iterator[T], enabled: ProgressArg, desc: str, total: int | None = None) -> Iterator[T]:
    """``it`` (frames) with progress: a tqdm bar (``enabled`` True), reports to a callback or a
    :class:`FrameCounter` (``desc`` the stage), or nothing. A bare callback gets ``total`` as its
    total; a counter passed down knows its total already."""
    counter = counter_of(enabled)
    if counter is not None:
        if counter is not enabled and total:
            counter.add_total(total)
        yield from counter.wrap(it, desc)
        return
    if not enabled:
        yield from it
        return
    from tqdm import tqdm

    with tqdm(it, desc=desc, unit="frame", total=total, file=sys.stderr, dynamic_ncols=True, leave=False) as bar:
        yield from bar


def chunk_bar(total: int, progress: ProgressArg, desc: str) -> Any:
    """A tqdm bar of ``total`` chunks on stderr when ``progress`` is True, else None (a callback
    or a counter is told by whoever finishes the chunks)."""
    if not progress or counter_of(progress) is not None:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="chunk", file=sys.stderr, dynamic_ncols=True)
