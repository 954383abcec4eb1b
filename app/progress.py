"""Progress of long work that the page and the 3D view can show while it runs: how much is done
out of how much (frames, fold fits, crop-box sizes), how long it has taken and how long it will
probably take still, or that it waits for a worker.

:class:`WorkProgress` is one piece of work; :class:`ProgressBoard` holds the feature builds
running or queued now by their build key (the state's caches' keys), so that any request or view
waiting for a build can say how far it is, even when the build runs in the state's low-priority
worker process (the worker sends its counts over a queue; see :meth:`app.state.InspectorState.isolate_builds`).

The time left is extrapolated from the rate so far (``elapsed / done * (total - done)``), only
once there is a rate to speak of (at least :data:`MIN_ELAPSED_FOR_ETA_S` of work and one unit done).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

#: No time-left estimate before this much work (s): the first frames include start-up costs.
MIN_ELAPSED_FOR_ETA_S = 1.0


def duration_text(seconds: float) -> str:
    """``~12 s``, ``~3 min``, ``~1.5 h`` (rounded: an estimate, not a promise)."""
    if seconds < 90:
        return f"~{max(1, round(seconds))} s"
    if seconds < 90 * 60:
        return f"~{round(seconds / 60)} min"
    return f"~{seconds / 3600:.1f} h"


@dataclass
class WorkProgress:
    """One piece of long work: ``done`` of ``total`` ``unit`` (0 total: not known yet).

    ``queued`` until :meth:`start` (it waits for a worker); ``stage`` says what part runs now
    (``features``, ``background``)."""

    what: str
    unit: str = "frames"
    done: int = 0
    total: int = 0
    stage: str = ""
    queued: bool = True
    created_s: float = field(default_factory=time.monotonic)
    started_s: float | None = None

    def start(self) -> None:
        if self.started_s is None:
            self.started_s = time.monotonic()
        self.queued = False

    def update(self, done: int, total: int, stage: str | None = None) -> None:
        """``done`` of ``total`` units; starts it if it was queued."""
        self.start()
        self.done, self.total = max(0, int(done)), max(0, int(total))
        if stage is not None:
            self.stage = stage

    @property
    def fraction(self) -> float:
        return min(1.0, self.done / self.total) if self.total else 0.0

    @property
    def elapsed_s(self) -> float:
        return 0.0 if self.started_s is None else time.monotonic() - self.started_s

    @property
    def eta_s(self) -> float | None:
        """Seconds probably left (None: not enough done to tell)."""
        if self.queued or not self.total or self.done <= 0 or self.elapsed_s < MIN_ELAPSED_FOR_ETA_S:
            return None
        return max(0.0, self.elapsed_s / self.done * (self.total - self.done))

    def text(self) -> str:
        """``features of run1 (10 m box) · run1: features · 1,200 / 3,800 frames, ~12 s left``, or queued."""
        if self.queued:
            waited = time.monotonic() - self.created_s
            return f"{self.what}: queued, waiting for the worker ({waited:.0f} s)"
        # the parts of the stage ("run1: background") that say more than what is being built
        stage = ": ".join(part for part in self.stage.split(": ") if part and part not in self.what)
        label = f"{self.what}{' · ' + stage if stage else ''}"
        if not self.total:
            return f"{label} · starting ({self.elapsed_s:.0f} s)"
        eta = self.eta_s
        left = f", {duration_text(eta)} left" if eta is not None else ""
        return f"{label} · {self.done:,} / {self.total:,} {self.unit}{left}"

    def snapshot(self) -> dict[str, Any]:
        """JSON form: what, stage, unit, done, total, fraction, queued, elapsed_s, eta_s, text."""
        eta = self.eta_s
        return {"what": self.what, "stage": self.stage, "unit": self.unit, "done": self.done, "total": self.total,
                "fraction": round(self.fraction, 4), "queued": self.queued, "elapsed_s": round(self.elapsed_s, 1),
                "eta_s": None if eta is None else round(eta, 1), "text": self.text()}


class ProgressBoard:
    """The builds running or queued now, by key (thread-safe). A build :meth:`open`s its entry
    (queued), reports through :meth:`reporter` and :meth:`close`s it when it ends."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries: dict[Hashable, WorkProgress] = {}

    def open(self, key: Hashable, what: str, unit: str = "frames") -> WorkProgress:
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                entry = self._entries[key] = WorkProgress(what=what, unit=unit)
            return entry

    def get(self, key: Hashable) -> WorkProgress | None:
        with self._lock:
            return self._entries.get(key)

    def close(self, key: Hashable) -> None:
        with self._lock:
            self._entries.pop(key, None)

    def update(self, key: Hashable, done: int, total: int, stage: str | None = None) -> None:
        entry = self.get(key)
        if entry is not None:
            entry.update(done, total, stage)

    def start(self, key: Hashable) -> None:
        entry = self.get(key)
        if entry is not None:
            entry.start()

    def reporter(self, key: Hashable) -> Callable[[int, int, str], None]:
        """``progress(done, total, stage)`` for the pipeline (:data:`rainfall_core.progress.ProgressFn`)."""
        return lambda done, total, stage: self.update(key, done, total, stage)

    def find(self, match: Callable[[Hashable], bool]) -> WorkProgress | None:
        """The first entry whose key satisfies ``match`` (running ones before queued ones)."""
        with self._lock:
            found = [e for k, e in self._entries.items() if match(k)]
        found.sort(key=lambda e: e.queued)
        return found[0] if found else None


def time_left_text(started_s: float, fraction: float) -> str:
    """``, ~40 s left`` from the time since ``started_s`` (monotonic) and the share done (empty
    until there is a rate to speak of)."""
    elapsed = time.monotonic() - started_s
    if fraction <= 0.0 or fraction >= 1.0 or elapsed < MIN_ELAPSED_FOR_ETA_S:
        return ""
    return f", {duration_text(elapsed / fraction * (1.0 - fraction))} left"


@contextmanager
def following(get: Callable[[], WorkProgress | None], report: Callable[[WorkProgress], None],
              interval_s: float = 0.25) -> Iterator[None]:
    """While the block runs, call ``report(entry)`` with ``get()`` (when not None) every
    ``interval_s``: a job or a view follows a build it waits for (its bar and text move)."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(interval_s):
            entry = get()
            if entry is not None:
                report(entry)

    thread = threading.Thread(target=loop, name="rainfall-follow-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=2)
