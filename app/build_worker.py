"""The low-priority process heavy feature builds run in under ``rainfall serve``, and the way
their progress comes back from it.

:class:`BuildWorker` keeps one spawned worker process (niced by
:data:`rainfall_core.workers.BACKGROUND_NICE`, ending with the service) and a queue the
worker's pipeline writes its progress to (:class:`_QueueProgress`, a picklable
``progress(done, total, stage)``); a thread of the service drains the queue onto an
:class:`app.progress.ProgressBoard` under each build's key. A build submitted while another
runs waits in the pool: its board entry stays *queued* until the worker says it starts.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from app.progress import ProgressBoard
from rainfall_core.errors import DataError


class BuildWorker:
    """One worker process for builds, their progress on ``board``; thread-safe."""

    def __init__(self, board: ProgressBoard) -> None:
        self.board = board
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Any = None
        self._thread: threading.Thread | None = None
        self._tokens = itertools.count(1)
        self._keys: dict[str, Any] = {}

    @property
    def started(self) -> bool:
        """Whether the worker process has been started (by a first build)."""
        return self._pool is not None

    def run(self, fn: Callable[..., Any], *args: Any, key: Any = None, **kwargs: Any) -> Any:
        """``fn(*args, progress=..., **kwargs)`` in the worker process (``fn`` and its arguments
        picklable), its progress on the board under ``key``; blocks until it is done. A worker
        that died (killed, out of memory) is a :class:`DataError`, and the next build starts a
        fresh one."""
        import multiprocessing as mp
        from concurrent.futures.process import BrokenProcessPool

        with self._lock:
            if self._pool is None:
                ctx = mp.get_context("spawn")
                if self._queue is None:
                    self._queue = ctx.Queue()
                    self._thread = threading.Thread(target=self._drain, daemon=True, name="rainfall-build-progress")
                    self._thread.start()
                self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_worker_init,
                                                 initargs=(self._queue,))
            pool = self._pool
            token = f"b{next(self._tokens)}"
            if key is not None:
                self._keys[token] = key
        try:
            return pool.submit(_run_reporting, token, fn, args, kwargs).result()
        except BrokenProcessPool as exc:
            with self._lock:
                if self._pool is pool:
                    self._pool = None
            raise DataError(f"the feature build worker stopped: {exc}") from None
        finally:
            with self._lock:
                self._keys.pop(token, None)

    def _drain(self) -> None:
        """Put the worker's messages (token, done, total, stage; or the token alone when a build
        starts) on the board until ``None`` arrives (:meth:`close`)."""
        while True:
            try:
                msg = self._queue.get()
            except (EOFError, OSError):
                return
            if msg is None:
                return
            with self._lock:
                key = self._keys.get(msg[0])
            if key is None:
                continue
            if len(msg) == 1:
                self.board.start(key)
            else:
                self.board.update(key, *msg[1:])

    def abandon(self) -> None:
        """End the worker process now (the service is going away): a running build is not
        finished, and the threads waiting for it get a :class:`DataError`; the next build would
        start a fresh worker."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            from rainfall_core.workers import stop_pool

            stop_pool(pool)

    def close(self) -> None:
        """Stop the worker (waits for a running build) and the progress thread."""
        with self._lock:
            pool, self._pool = self._pool, None
            queue, self._queue = self._queue, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if queue is not None:
            queue.put(None)
            if self._thread is not None:
                self._thread.join(timeout=5)
            queue.close()


#: In the worker process: the queue its progress goes to (set by :func:`_worker_init`).
_PROGRESS_QUEUE: Any = None


def _worker_init(progress_queue: Any = None) -> None:
    """In the worker process: lower its priority (the service comes first), end it when the
    service process is gone (:func:`rainfall_core.workers.watch_parent`; PR_SET_PDEATHSIG would
    follow the thread that happened to start the process, not the service) and keep the queue
    its progress goes to."""
    import os

    from rainfall_core.workers import BACKGROUND_NICE, watch_parent

    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue
    try:
        os.nice(BACKGROUND_NICE)
    except OSError:
        pass
    watch_parent(os.getppid())


class _QueueProgress:
    """A pipeline ``progress(done, total, stage)`` in the worker: onto the queue, tagged with the
    build's token (picklable: it travels with the task)."""

    def __init__(self, token: str) -> None:
        self.token = token

    def __call__(self, done: int, total: int, stage: str) -> None:
        if _PROGRESS_QUEUE is not None:
            _PROGRESS_QUEUE.put((self.token, int(done), int(total), str(stage)))


def _run_reporting(token: str, fn: Callable[..., Any], args: tuple, kwargs: dict[str, Any]) -> Any:
    """In the worker: say the build starts (it was queued until now), run it with its progress."""
    if _PROGRESS_QUEUE is not None:
        _PROGRESS_QUEUE.put((token,))
    return fn(*args, progress=_QueueProgress(token), **kwargs)
