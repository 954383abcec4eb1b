"""Worker process pools whose workers never outlive the process that started them.

Every process pool of the project (feature chunks, experiment tables and models, tuning folds)
comes from :func:`process_pool` / :func:`make_pool`. Compared with a plain
``ProcessPoolExecutor(mp_context=spawn)``:

* a worker dies with its parent, however the parent ends (SIGKILL included): on Linux the
  kernel sends it SIGKILL (``prctl(PR_SET_PDEATHSIG)``, set through ctypes); everywhere, a
  watchdog thread in the worker polls the parent's process id and exits once it changes;
* workers ignore SIGINT: Ctrl-C in a terminal goes to the whole process group, and only the
  parent should answer it (one "interrupted" line, not a KeyboardInterrupt traceback from each
  worker that is still importing modules);
* every worker runs BLAS on one thread (:data:`BLAS_THREAD_VARS` set before any task, and
  threadpoolctl limiting the libraries already loaded): the pools run one worker per core, and
  two workers each starting a thread per core would fight over the cores (this is the one place
  of that rule; the service processes follow it too, see :func:`one_blas_thread`);
* when the block using the pool raises (an error, KeyboardInterrupt, SIGTERM turned into one by
  the CLI), queued tasks are cancelled and running workers are terminated at once, instead of
  waiting for their tasks to finish as ``ProcessPoolExecutor.__exit__`` does.

Spawned (not forked) processes: safe beside the web service's threads, and the same on every OS.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

#: Seconds between two checks of the parent's process id in a worker (the portable fallback;
#: on Linux the kernel ends the worker at once).
PARENT_POLL_S = 0.5
#: Seconds to wait for terminated workers to exit before they are killed.
TERMINATE_WAIT_S = 5.0

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
#: The environment variables that size the BLAS / OpenMP thread pools; a worker sets each to 1.
#: Niceness added to a service's background processes (the inspector's feature-build worker and its
#: 3D views' process): the interactive API, at the normal priority, comes first on a busy host.
BACKGROUND_NICE = 10
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cap_workers(requested: int) -> int:
    """At most one worker process per usable CPU: more only add start-up time and memory (each
    imports the whole pipeline, ~180 MB) while they take turns on the same cores."""
    return max(1, min(int(requested), usable_cpus()))


def workers_note(requested: int | None, option: str = "--workers") -> str | None:
    """The one-line note a command prints when ``requested`` workers are capped, else None."""
    cpus = usable_cpus()
    if requested is None or requested <= cpus:
        return None
    return f"note: {option} {requested} is more than the {cpus} CPUs this process can use; using {cpus}"


def _die_with_parent(parent_pid: int) -> None:
    """In a worker: arrange to end when ``parent_pid`` ends (see the module docstring)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    watch_parent(parent_pid)


def watch_parent(parent_pid: int) -> None:
    """In a worker: end the process (exit 1) as soon as ``parent_pid`` is no longer its parent;
    a daemon thread polls every :data:`PARENT_POLL_S` seconds. Portable, and unlike
    ``PR_SET_PDEATHSIG`` it follows the parent process, not the thread that started the worker."""
    if os.getppid() != parent_pid:  # the parent died already
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def one_blas_thread() -> None:
    """In a worker or a service process: BLAS and OpenMP on one thread, for the libraries loaded
    now (threadpoolctl) and those loaded later (the environment variables).

    A service (``rainfall serve``, its 3D views' process, the live service) answers small
    requests (a 100-row posterior multiplies a 100 x 45 matrix), and OpenBLAS's second thread
    only spin-waits after each call: measured, a 100-row ``/api/predict`` cost 30 ms of server
    CPU with two threads, 7.5 ms with one, and on a busy host that spinning takes the core the
    other requests wait for."""
    os.environ.update({k: "1" for k in BLAS_THREAD_VARS})
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # the environment variables still hold for libraries loaded from now on
        return
    threadpool_limits(1)


def _worker_start(parent_pid: int, initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    one_blas_thread()
    if initializer is not None:
        initializer(*initargs)


class _Pool(ProcessPoolExecutor):
    """ProcessPoolExecutor whose workers start with SIGINT ignored.

    The worker's initializer ignores SIGINT too late for a Ctrl-C that arrives while the worker
    still imports modules; a disposition of SIG_IGN inherited through exec is kept by Python,
    so the parent ignores SIGINT for the instant of each spawn (main thread only: signal
    handlers can only be changed there).
    """

    def _spawn_process(self) -> None:  # CPython 3.9+ internal, called for each new worker
        # _spawn_process is private to CPython's ProcessPoolExecutor (absent from typeshed's stub).
        if threading.current_thread() is not threading.main_thread():
            super()._spawn_process()  # type: ignore[misc]
            return
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            super()._spawn_process()  # type: ignore[misc]
        finally:
            signal.signal(signal.SIGINT, previous)


def make_pool(max_workers: int, *, initializer: Callable[..., Any] | None = None,
              initargs: tuple = ()) -> ProcessPoolExecutor:
    """A spawned process pool of ``max_workers`` workers that die with this process.

    ``initializer(*initargs)`` runs in each worker after its set-up. The caller shuts it down:
    ``pool.shutdown()`` when done, :func:`stop_pool` on an error or interrupt. At most one worker
    per usable CPU (:func:`cap_workers`).
    """
    return _Pool(max_workers=cap_workers(max_workers), mp_context=mp.get_context("spawn"), initializer=_worker_start,
                 initargs=(os.getpid(), initializer, tuple(initargs)))


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """End ``pool`` now: cancel queued tasks, terminate running workers, reap them."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        with contextlib.suppress(Exception):
            p.terminate()
    with contextlib.suppress(Exception):
        pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + TERMINATE_WAIT_S
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(1.0)


@contextlib.contextmanager
def process_pool(max_workers: int, *, initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> Iterator[ProcessPoolExecutor]:
    """``with process_pool(n) as pool:`` :func:`make_pool`, shut down at the end of the block:
    normally (waiting for the tasks) when it ends normally, at once (:func:`stop_pool`) when it raises."""
    pool = make_pool(max_workers, initializer=initializer, initargs=initargs)
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)
