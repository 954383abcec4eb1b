"""Background jobs of the inspector: one lifecycle and one registry for every kind (training,
model selection, crop sweeps).

A :class:`Job` is queued, then running, then done or failed; :meth:`Job.run` is the lifecycle
(the work's own exceptions end it as failed with their message: the service keeps running).
A :class:`JobRegistry` hands out the ids of one kind, keeps its jobs and finds them by id.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Generic, Literal, TypeVar

from rainfall_core.errors import RainfallError

JobStatus = Literal["queued", "running", "done", "failed"]


@dataclass(kw_only=True)
class Job:
    """What every background job reports. ``progress`` in [0, 1]; ``stage`` one line of what it
    does now; ``error`` the message of a failed job; times in unix s."""

    id: str
    status: JobStatus = "queued"
    progress: float = 0.0
    stage: str = "queued"
    error: str | None = None
    created_s: float = field(default_factory=time.time)
    finished_s: float | None = None

    def report(self, fraction: float, stage: str) -> None:
        """Progress of the running work: ``fraction`` done (never going back), ``stage`` now."""
        self.progress = max(self.progress, min(1.0, float(fraction)))
        self.stage = stage

    def run(self, work: Callable[[], None]) -> None:
        """Run ``work`` as this job: running, then done (progress 1) or failed with the message of
        what it raised (a user-facing error's own text, else the exception's type and text)."""
        self.status = "running"
        try:
            work()
        except Exception as exc:  # noqa: BLE001 - any failure is reported; the service keeps running
            self.error = str(exc) if isinstance(exc, RainfallError) else f"{type(exc).__name__}: {exc}"
            self.status, self.stage = "failed", "failed"
        else:
            self.status, self.stage, self.progress = "done", "done", 1.0
        finally:
            self.finished_s = time.time()


def queue_note(jobs: Iterable[Job]) -> str:
    """The stage of a job submitted now behind ``jobs`` that share its thread: "queued behind j1,
    t2" naming the unfinished ones (plain "queued" when none is)."""
    ahead = [j.id for j in jobs if j.status in ("queued", "running")]
    return f"queued behind {', '.join(ahead)}" if ahead else "queued"


J = TypeVar("J", bound=Job)


class JobRegistry(Generic[J]):
    """The jobs of one kind: ids ``<prefix>1``, ``<prefix>2``, ...; ``get`` raises ``unknown``
    (the API's 404) naming the kind for an id it never gave."""

    def __init__(self, prefix: str, kind: str, unknown: type[Exception] = KeyError) -> None:
        self.kind = kind
        self._unknown = unknown
        self._ids = (f"{prefix}{i}" for i in itertools.count(1))
        self._jobs: dict[str, J] = {}
        self._lock = threading.Lock()

    def add(self, make: Callable[[str], J]) -> J:
        """Register the job ``make(new id)`` and return it."""
        with self._lock:
            job = make(next(self._ids))
            self._jobs[job.id] = job
        return job

    def get(self, job_id: str) -> J:
        with self._lock:
            try:
                return self._jobs[job_id]
            except KeyError:
                raise self._unknown(f"unknown {self.kind} '{job_id}'") from None

    def all(self) -> list[J]:
        with self._lock:
            return list(self._jobs.values())
