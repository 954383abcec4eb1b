"""The inspector's 3D views served from their own, lower-priority process (``rainfall serve``).

Why: the views are the heavy part of the service (each browser's playback decodes, colours and
encodes ~10 clouds a second and rebuilds its plotly panels), and in one Python process they
share the interpreter lock with the API: under 8 watching browsers the API's p95 grew from
~30 ms to over a second on a busy host. In their own process, niced by
:data:`rainfall_core.workers.BACKGROUND_NICE` like the feature-build worker, the views take
the CPU the API leaves; a page request never waits for a cloud.

:class:`ViewProcess` (in the API process) starts the view process and stands for its viewer:
``/api/view`` calls its :meth:`~ViewProcess.views_state` and :meth:`~ViewProcess.move`, which
the view process answers with :mod:`app.viewer.page_link`. The view process has its own
:class:`app.state.InspectorState` over the same session (the same cache folder: it reads the
features the API process built) and keeps it in step with the API process's over one pipe:

- API -> views, notes in order: every registered model (:class:`app.model_registry.ModelEntry`,
  adopted under its own id), the active model, the shared cutoff, the start-up progress, stop;
- views -> API, calls: a view's *Use model* / *Train one with these settings* buttons activate
  or train in the API process (so the page lists the model), and a training job's progress;
  notes: the crop box / noise mode a view switched to (the API's new default settings).

Messages are Python objects pickled over a ``multiprocessing`` pipe between these two processes
of one service (never a file, never another program). The view process ignores SIGINT (Ctrl-C
goes to the whole process group; the API process ends it) and ends by itself when the API
process is gone.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

from app.state import InspectorState, UnknownIdError
from app.viewer.page_link import ViewUnavailableError
from rainfall_core.errors import ConfigError, DataError, RainfallError

#: Seconds the API process waits for the view process to listen (it imports viser and opens the
#: session: a few seconds, more on a busy host) before ``serve`` gives up with a message.
READY_TIMEOUT_S = 180.0
#: Seconds a call across the pipe may take before it is answered "not answering" (503 for
#: ``/api/view``; a view's button says it in its status line).
CALL_TIMEOUT_S = 30.0
#: Seconds between two start-up progress notes to the views while the start-up runs.
STARTUP_NOTE_S = 0.5
#: Seconds the view process gets to stop its views before it is terminated.
STOP_WAIT_S = 10.0
#: Seconds between two looks of a view at a training job it started in the API process.
JOB_REFRESH_S = 0.2

#: Errors that cross the pipe as themselves (by name); any other arrives as a RainfallError.
_ERRORS: dict[str, type[Exception]] = {cls.__name__: cls for cls in (UnknownIdError, ConfigError, DataError,
                                                                     RainfallError)}


def _error_name(exc: BaseException, default: str) -> str:
    """The name ``exc`` crosses the pipe as: its nearest class in ``_ERRORS``, else ``default``."""
    return next((c.__name__ for c in type(exc).__mro__ if c.__name__ in _ERRORS), default)


class ViewProcessError(ViewUnavailableError):
    """The 3D view process did not start, has stopped or did not answer in time."""


def _say(message: str) -> None:
    print(f"rainfall: {message}", file=sys.stderr, flush=True)


class _Link:
    """One end of the duplex pipe: ``note(op, **kw)`` (one way; handled in order, on one thread of
    the other end) and ``call(op, **kw)`` (answered; handled on a thread of its own there).

    ``handlers``: op -> function of the keywords. A note's error is said on stderr and the link
    goes on; a call's error is raised at the caller (as itself when it is one of ``_ERRORS``).
    The thread reading the pipe runs no handler: a note whose handler waits (a view's lock held
    by a button waiting for its call's answer) can never keep an answer from being read."""

    def __init__(self, conn: Any, handlers: dict[str, Callable[..., Any]], *, name: str) -> None:
        self.conn = conn
        self.handlers = handlers
        self.name = name
        self.closed = threading.Event()
        self._send_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._replies: dict[int, Future] = {}
        self._replies_lock = threading.Lock()
        self._notes: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._apply_notes, name=f"rainfall-{name}-notes", daemon=True).start()
        self._reader = threading.Thread(target=self._read, name=f"rainfall-{name}-link", daemon=True)
        self._reader.start()

    def _send(self, message: tuple) -> bool:
        if self.closed.is_set():
            return False
        try:
            with self._send_lock:
                self.conn.send(message)
            return True
        except (OSError, EOFError, ValueError):  # the other end is gone (ValueError: our end closed)
            self._close()
            return False

    def note(self, op: str, **kwargs: Any) -> None:
        self._send(("note", op, kwargs))

    def call(self, op: str, timeout_s: float = CALL_TIMEOUT_S, **kwargs: Any) -> Any:
        future: Future = Future()
        call_id = next(self._ids)
        with self._replies_lock:
            self._replies[call_id] = future
        if not self._send(("call", call_id, op, kwargs)):
            with self._replies_lock:
                self._replies.pop(call_id, None)
            raise ViewProcessError(f"the {self.name} process has stopped")
        try:
            return future.result(timeout_s)
        except FutureTimeout:
            raise ViewProcessError(f"the {self.name} process did not answer within {timeout_s:g} s") from None
        finally:
            with self._replies_lock:
                self._replies.pop(call_id, None)

    def _read(self) -> None:
        while not self.closed.is_set():
            try:
                message = self.conn.recv()
            except (OSError, EOFError, ValueError):
                break
            kind = message[0]
            if kind == "note":
                self._notes.put(message[1:])
            elif kind == "call":
                threading.Thread(target=self._answer, args=message[1:], name=f"rainfall-{self.name}-call",
                                 daemon=True).start()
            elif kind == "reply":
                _, call_id, ok, value = message
                with self._replies_lock:
                    future = self._replies.get(call_id)
                if future is not None:
                    if ok:
                        future.set_result(value)
                    else:
                        name, text = value
                        future.set_exception(_ERRORS.get(name, RainfallError)(text))
        self._close()

    def _apply_notes(self) -> None:
        while (item := self._notes.get()) is not None:
            op, kwargs = item
            try:
                self.handlers[op](**kwargs)
            except Exception as exc:  # noqa: BLE001 - one bad note must not end the link
                _say(f"{self.name}: {op}: {type(exc).__name__}: {exc}")

    def _answer(self, call_id: int, op: str, kwargs: dict[str, Any]) -> None:
        try:
            reply: tuple = ("reply", call_id, True, self.handlers[op](**kwargs))
        except Exception as exc:  # noqa: BLE001 - answered to the caller, who says it
            text = str(exc) if isinstance(exc, RainfallError) else f"{type(exc).__name__}: {exc}"
            reply = ("reply", call_id, False, (_error_name(exc, "RainfallError"), text))
        self._send(reply)

    def _close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        self._notes.put(None)  # the notes read so far are still applied, then their thread ends
        with self._replies_lock:
            waiting, self._replies = list(self._replies.values()), {}
        for future in waiting:
            if not future.done():
                future.set_exception(ViewProcessError(f"the {self.name} process has stopped"))

    def close(self) -> None:
        self._close()
        try:
            self.conn.close()
        except OSError:
            pass


# ---- the API process's side -------------------------------------------------------------------

class ViewProcess:
    """The 3D views of ``state``'s (first) session, served by viser from their own process.

    Args:
        state: the API process's state; its models, active model and cutoff are mirrored.
        host, port: where viser listens.
        startup: the API process's :class:`app.startup.Startup` (its progress is mirrored), or None.
        foxglove: (host, port) of a Foxglove WebSocket the views' time cursor drives
            (:class:`app.foxglove.playback.SessionFoxglove`, run with the views), or None.
        viewer_options: further keywords of :class:`app.viewer.InspectorViewer` (e.g.
            ``start_playing``).

    Raises :class:`ViewProcessError` (or the ConfigError the view process met, e.g. a port taken)
    when the views do not come up; ``stop()`` ends them.
    """

    def __init__(self, state: InspectorState, *, host: str, port: int, startup: Any = None,
                 foxglove: tuple[str, int] | None = None, viewer_options: dict[str, Any] | None = None) -> None:
        self.state = state
        self.session_id = state.session_ids[0]
        self.startup = startup
        self.port: int = port
        self.foxglove_url: str | None = None
        self._ready = threading.Event()
        self._failure: tuple[str, str] | None = None
        self._stopping = threading.Event()
        ctx = mp.get_context("spawn")
        here, there = ctx.Pipe(duplex=True)
        session = state.session(self.session_id)
        self.process = ctx.Process(target=_view_process_main, name="rainfall-views",
                                   args=(there, session, host, port, foxglove, dict(viewer_options or {}),
                                         startup is not None))
        _start_ignoring_sigint(self.process)
        there.close()
        self._link = _Link(here, {"ready": self._on_ready, "failed": self._on_failed,
                                  "activate": self._activate, "submit_training": self._submit_training,
                                  "job": self._job, "view_settings": self._view_settings}, name="3D view")
        # Listeners first, then what exists already: a model registered in between arrives twice
        # (the view process keeps the first).
        state.on_model_added(lambda entry: self._link.note("model", entry=entry))
        state.on_active_model_changed(lambda mid: self._link.note("active", model_id=mid))
        state.on_cutoff_changed(lambda value: self._link.note("cutoff", value=value))
        for entry in state.models():
            self._link.note("model", entry=entry)
        if state.active_model_id is not None:
            self._link.note("active", model_id=state.active_model_id)
        self._link.note("cutoff", value=state.cutoff)
        if startup is not None:
            threading.Thread(target=self._follow_startup, name="rainfall-views-startup", daemon=True).start()
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        threading.Thread(target=self._watch, name="rainfall-views-watch", daemon=True).start()

    def _watch(self) -> None:
        """Say once when the view process ends while the service runs (the page and API go on;
        ``/api/view`` answers 503 from then on)."""
        self.process.join()
        if not self._stopping.is_set():
            self._link.close()
            _say(f"the 3D view process stopped (exit code {self.process.exitcode}); the page and its API go on "
                 "without the 3D view")

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not self._ready.wait(0.1):
            if self._failure is not None:
                name, text = self._failure
                raise _ERRORS.get(name, ViewProcessError)(text)
            if not self.process.is_alive():
                raise ViewProcessError(f"the 3D view process ended at its start (exit code {self.process.exitcode})")
            if time.monotonic() > deadline:
                raise ViewProcessError(f"the 3D view process did not start within {READY_TIMEOUT_S:g} s")

    # ---- notes and calls from the view process -----------------------------------------------

    def _on_ready(self, port: int, foxglove_url: str | None) -> None:
        self.port, self.foxglove_url = int(port), foxglove_url
        self._ready.set()

    def _on_failed(self, error: str, message: str) -> None:
        self._failure = (error, message)

    def _activate(self, model_id: str) -> None:
        self.state.activate(model_id)

    def _submit_training(self, model_config: Any, settings: Any, name: str, activate: bool) -> str:
        return self.state.submit_training(model_config, settings, name=name, activate=activate).id

    def _job(self, job_id: str) -> dict[str, Any]:
        job = self.state.job(job_id)
        return {"status": job.status, "progress": job.progress, "stage": job.stage, "error": job.error,
                "model_id": job.model_id}

    def _view_settings(self, settings: Any) -> None:
        self.state.set_view_settings(settings)

    def _follow_startup(self) -> None:
        """The start-up's progress to the views until it is over (its last state included)."""
        startup = self.startup
        while not self._stopping.is_set() and not self._link.closed.is_set():
            done = startup.done.wait(STARTUP_NOTE_S)
            self._link.note("startup", snapshot=startup.snapshot())
            if done:
                return

    # ---- what /api/view asks --------------------------------------------------------------------

    def views_state(self) -> dict[str, Any]:
        """:func:`app.viewer.page_link.views_state`, answered by the view process."""
        return self._link.call("views_state")

    def move(self, *, recording: str | None = None, t_s: float | None = None,
             colouring: dict[str, Any] | None = None) -> dict[str, Any]:
        """:func:`app.viewer.page_link.move_views`, done by the view process."""
        return self._link.call("move", recording=recording, t_s=t_s, colouring=colouring)

    @property
    def alive(self) -> bool:
        return self.process.is_alive() and not self._link.closed.is_set()

    def stop(self) -> None:
        """Stop the views (they close their viser server and Foxglove socket), then the process."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        self._link.note("stop")
        self.process.join(STOP_WAIT_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
        self._link.close()


def _start_ignoring_sigint(process: Any) -> None:
    """Start ``process`` with SIGINT ignored from its first instruction (inherited through exec;
    Ctrl-C during its imports would otherwise print a traceback there): the disposition is
    switched in this process for the instant of the spawn (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        process.start()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        process.start()
    finally:
        signal.signal(signal.SIGINT, previous)


# ---- the view process's side ------------------------------------------------------------------

class _RemoteJob:
    """A training job run by the API process, as a view's *Train* button follows it: ``id``,
    ``status``, ``progress``, ``stage``, ``error``, ``model_id`` (re-read at most every
    :data:`JOB_REFRESH_S`)."""

    def __init__(self, link: _Link, job_id: str) -> None:
        self.id = job_id
        self._link = link
        self._fields: dict[str, Any] = {"status": "queued", "progress": 0.0, "stage": "queued", "error": None,
                                        "model_id": None}
        self._read_s = -float("inf")

    def _field(self, name: str) -> Any:
        if time.monotonic() - self._read_s > JOB_REFRESH_S and self._fields["status"] in ("queued", "running"):
            try:
                self._fields = self._link.call("job", job_id=self.id)
            except RainfallError as exc:
                self._fields = {**self._fields, "status": "failed", "error": str(exc)}
            self._read_s = time.monotonic()
        return self._fields[name]

    status = property(lambda self: self._field("status"))
    progress = property(lambda self: self._field("progress"))
    stage = property(lambda self: self._field("stage"))
    error = property(lambda self: self._field("error"))
    model_id = property(lambda self: self._field("model_id"))


class ViewHostState(InspectorState):
    """The view process's state: the session's datasets and timelines of its own, the API
    process's models (adopted as they come), and what a view changes sent to the API process."""

    link: _Link | None = None

    def activate(self, model_id: str):
        if self.link is None:
            return super().activate(model_id)
        self.link.call("activate", model_id=model_id)  # its "model" and "active" notes come (and apply) too
        deadline = time.monotonic() + CALL_TIMEOUT_S
        while True:
            try:
                return self.model(model_id)
            except UnknownIdError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def submit_training(self, model_config: Any, settings: Any, *, name: str = "", activate: bool = False) -> Any:
        if self.link is None:
            return super().submit_training(model_config, settings, name=name, activate=activate)
        job_id = self.link.call("submit_training", model_config=model_config, settings=settings, name=name,
                                activate=activate)
        return _RemoteJob(self.link, job_id)

    def set_view_settings(self, settings: Any) -> None:
        super().set_view_settings(settings)
        if self.link is not None:
            self.link.note("view_settings", settings=settings)


class _ViewHost:
    """The view process: its state, its viewer (and Foxglove playback) and the notes that keep
    the state in step with the API process's."""

    def __init__(self, conn: Any, session: Any, follows_startup: bool) -> None:
        from app.startup import Startup

        self.stop = threading.Event()
        self.state = ViewHostState([session], progress=False)
        self.startup = Startup() if follows_startup else None
        self.viewer: Any = None
        self._pending_active: str | None = None
        self._lock = threading.Lock()
        self.link = _Link(conn, {"model": self._model, "active": self._active, "cutoff": self._cutoff,
                                 "startup": self._startup, "stop": lambda: self.stop.set(),
                                 "views_state": lambda: self._viewer().views_state(),
                                 "move": lambda **kw: self._viewer().move(**kw)}, name="inspector API")
        self.state.link = self.link

    def _viewer(self) -> Any:
        if self.viewer is None:
            raise ViewProcessError("the 3D view is still starting")
        return self.viewer

    def _model(self, entry: Any) -> None:
        self.state.registry.adopt(entry)
        with self._lock:
            pending = self._pending_active == entry.id
        if pending:
            self._active(entry.id)

    def _active(self, model_id: str) -> None:
        with self._lock:
            known = model_id in {e.id for e in self.state.models()}
            self._pending_active = None if known else model_id
        if known:
            self.state.registry.activate(model_id)  # the views' listeners redraw

    def _cutoff(self, value: float) -> None:
        self.state.set_cutoff(value)

    def _startup(self, snapshot: dict[str, Any]) -> None:
        s = self.startup
        if s is None:
            return
        s.stage, s.progress, s.error = snapshot["stage"], float(snapshot["progress"]), snapshot["error"]
        s.model_ready, s.started_s = bool(snapshot["model_ready"]), time.monotonic() - float(snapshot["elapsed_s"])
        s.status = snapshot["status"]  # last: a view that sees "done" finds the rest in place
        if s.status != "running":
            s.finished_s = time.monotonic()
            s.done.set()

    def serve(self, host: str, port: int, foxglove: tuple[str, int] | None, viewer_options: dict[str, Any]) -> None:
        from app.viewer import InspectorViewer

        fox = None
        try:
            try:
                self.state.isolate_builds()  # a view's new crop box builds in the low-priority worker
                self.viewer = InspectorViewer(self.state, host=host, port=port, startup=self.startup,
                                              **viewer_options)
                if foxglove is not None:
                    from app.foxglove.playback import SessionFoxglove
                    from app.foxglove.publisher import FoxglovePublisher

                    fox = SessionFoxglove(self.state, FoxglovePublisher(*foxglove, playback=True),
                                          viewer=self.viewer).start()
            except Exception as exc:  # noqa: BLE001 - said by the API process (one line, exit 2)
                text = str(exc) if isinstance(exc, RainfallError) else f"3D view: {type(exc).__name__}: {exc}"
                self.link.note("failed", error=_error_name(exc, "ViewProcessError"), message=text)
                return
            self.link.note("ready", port=self.viewer.port, foxglove_url=None if fox is None else fox.publisher.url)
            while not self.stop.wait(0.5) and not self.link.closed.is_set():
                pass
        finally:
            if fox is not None:
                fox.stop()
            if self.viewer is not None:
                self.viewer.stop()
            self.state.close(abandon_builds=True)
            self.link.close()


def _view_process_main(conn: Any, session: Any, host: str, port: int, foxglove: tuple[str, int] | None,
                       viewer_options: dict[str, Any], follows_startup: bool) -> None:
    """The view process: lower priority, end with the API process, serve the views until told
    to stop (or the pipe closes, or SIGTERM)."""
    from app.viser_clients import quiet_malformed_messages
    from rainfall_core.workers import BACKGROUND_NICE, one_blas_thread, watch_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    one_blas_thread()  # a service process (see there)
    try:
        os.nice(BACKGROUND_NICE)
    except OSError:
        pass
    watch_parent(os.getppid())
    quiet_malformed_messages()
    host_ = _ViewHost(conn, session, follows_startup)
    signal.signal(signal.SIGTERM, lambda *_: host_.stop.set())
    host_.serve(host, port, foxglove, viewer_options)
