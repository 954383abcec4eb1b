"""The inspector's datasets: its sessions, the dataset settings of a request, and the caches of
what is built from them (problems, frame tables, noise frames, disdrometer traces, timelines).

A request's dataset is resolved in one place: :meth:`Datasets.request_settings` merges the
request's fields over the settings in force (the session's ``[features]``, or what the 3D view
switched to) by :meth:`rainfall_core.settings.DatasetSettings.with_overrides` and checks the
result with the session's one :class:`rainfall_core.dataset.DatasetResolver` (its manifest
parsed once per session, each distinct setting resolved once); :meth:`Datasets.config` is the
resolved dataset every build reads.

Everything is computed lazily and cached in bounded LRU caches (:class:`app.cache.BoundedCache`,
bounds in ``CACHE_BOUNDS``); concurrent requests for one missing value compute it once (single
flight). Heavy builds (frame tables and noise frames of a new crop box, problems) run in the
calling thread, or, once :meth:`Datasets.isolate_builds` was called (``rainfall serve`` does), in
one low-priority worker process (:mod:`app.build_worker`); their progress is on
:attr:`Datasets.builds`. :meth:`Datasets.start_build` runs any of them in the background and
hands back a future (the API answers 202 with progress while it runs).
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from app.build_worker import BuildWorker
from app.cache import BoundedCache
from app.progress import ProgressBoard, WorkProgress
from rainfall_core.dataset import DatasetConfig, resolver_for
from rainfall_core.errors import DataError, RainfallError
from rainfall_core.io.session import Session
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings
from rainfall_core.timeline import DisdrometerTrace, RecordingTimeline

_MiB = 1024 * 1024
#: Bounds of the in-memory caches: (most entries, most bytes or None). The disk caches of the
#: pipeline stay where they are; these bound what the process holds in memory.
CACHE_BOUNDS: dict[str, tuple[int, int | None]] = {
    "problems": (8, 512 * _MiB), "evaluation": (32, 64 * _MiB), "frame tables": (16, 256 * _MiB),
    "noise frames": (4, 768 * _MiB), "timelines": (8, 256 * _MiB), "disdrometer": (32, 64 * _MiB),
    "raw times": (32, 16 * _MiB),
}
#: Background builds (feature builds started by the API) running at once.
BUILD_THREADS = 4


class UnknownIdError(RainfallError):
    """A session, recording, model, job or frame id that does not exist (the API answers 404)."""


class ForbiddenPathError(RainfallError):
    """A path outside every configured session folder (the API answers 403)."""


def slug(text: str) -> str:
    """A URL-safe id made of ``[a-z0-9_-]``."""
    s = re.sub(r"[^a-z0-9_-]+", "-", text.lower()).strip("-")
    return s or "session"


def bounded_cache(name: str) -> BoundedCache:
    """The in-memory cache ``name`` with its :data:`CACHE_BOUNDS`."""
    entries, nbytes = CACHE_BOUNDS[name]
    return BoundedCache(name, max_entries=entries, max_bytes=nbytes)


def describe_settings(settings: DatasetSettings) -> str:
    """``10 m box, 10 s windows, noise none`` (for progress texts)."""
    return f"{settings.crop_size_m:g} m box, {settings.duration_s:g} s windows, noise {settings.noise}"


class Datasets:
    """Sessions, the dataset settings of requests and the features built from them.

    Args:
        sessions: the session folders the service may read (ids are slugs of their names).
        problem: optionally a regression problem given directly (no session): it is the dataset
            of ``DatasetSettings(None)`` and has no frames or timelines.
        progress: show tqdm progress on stderr for long work (feature building).
    """

    def __init__(self, sessions: Sequence[Session] = (), *, problem: RegressionProblem | None = None,
                 progress: bool = False) -> None:
        self._lock = threading.RLock()
        self._sessions: dict[str, Session] = {}
        for s in sessions:
            sid, n = slug(s.name), 2
            while sid in self._sessions:
                sid, n = f"{slug(s.name)}-{n}", n + 1
            self._sessions[sid] = s
        self.progress = progress
        self._problems = bounded_cache("problems")
        if problem is not None:  # given, not rebuildable: never evicted
            self._problems.put(DatasetSettings(None), problem, pinned=True)
        self._timelines = bounded_cache("timelines")
        self._frames = bounded_cache("noise frames")
        self._frame_tables = bounded_cache("frame tables")
        self._disdro = bounded_cache("disdrometer")
        self._raw_times = bounded_cache("raw times")
        self._view_settings: dict[str, DatasetSettings] = {}
        # Background builds started by the API (single flight per key) and, once isolated, the
        # low-priority process heavy builds run in.
        self._builds: dict[tuple, Future] = {}
        self._build_started: dict[tuple, float] = {}
        self._build_executor = ThreadPoolExecutor(max_workers=BUILD_THREADS, thread_name_prefix="rainfall-build")
        self._isolated = False
        #: Progress of the feature builds running or queued now, by their cache key.
        self.builds = ProgressBoard()
        self._worker = BuildWorker(self.builds)

    # ---- sessions ---------------------------------------------------------------------------

    @property
    def session_ids(self) -> list[str]:
        return list(self._sessions)

    def session(self, session_id: str) -> Session:
        try:
            return self._sessions[session_id]
        except KeyError:
            known = ", ".join(self._sessions) or "none"
            raise UnknownIdError(f"unknown session '{session_id}' (known: {known})") from None

    def recording(self, session_id: str, name: str):
        session = self.session(session_id)
        for rec in session.recordings:
            if rec.name == name:
                return rec
        raise UnknownIdError(f"session '{session_id}' has no recording '{name}' "
                             f"(recordings: {', '.join(r.name for r in session.recordings)})")

    def resolve_in_session(self, session_id: str, relative: str) -> Path:
        """The absolute path of ``relative`` inside the session folder; anything that escapes it
        (``..``, absolute paths, symlinks pointing out) raises :class:`ForbiddenPathError`."""
        root = self.session(session_id).root.resolve()
        rel = Path(relative)
        if rel.is_absolute() or not relative or "\x00" in relative:
            raise ForbiddenPathError(f"path '{relative}' must be relative to the session folder")
        try:
            target = (root / rel).resolve()
        except (RuntimeError, OSError):  # a symbolic link loop: it leads nowhere inside the folder either
            raise ForbiddenPathError(f"path '{relative}' lies outside the session folder (a symbolic link "
                                     "loop)") from None
        if not target.is_relative_to(root):
            raise ForbiddenPathError(f"path '{relative}' lies outside the session folder")
        return target

    # ---- the dataset of a request -------------------------------------------------------------

    def default_settings(self, session_id: str | None = None, *, manifest: bool = False) -> DatasetSettings:
        """The dataset settings used when a request does not say: the session's ``[features]``
        defaults, or the settings the viewer last switched to (``manifest``: always the former)."""
        if session_id is None:
            if not self._sessions:
                return DatasetSettings(None)
            session_id = next(iter(self._sessions))
        with self._lock:
            if session_id in self._view_settings and not manifest:
                return self._view_settings[session_id]
        return resolver_for(self.session(session_id)).default_settings(session_id)

    def request_settings(self, session_id: str | None, **fields: Any) -> DatasetSettings:
        """The checked dataset of a request: its ``fields`` (DatasetSettings keywords; None: not
        given) over :meth:`default_settings` of ``session_id`` (the first session when None; the
        service's problem when it has no session). ConfigError / DataError / UnknownIdError
        naming the field and the rule."""
        sid = session_id if session_id is not None or not self._sessions else self.session_ids[0]
        if sid is None:
            if any(v is not None for v in fields.values()):
                raise DataError("crop_size_m, duration_s, noise, exclude_boxes and the intensity range need a session: "
                                "this service has none")
            return self.check(DatasetSettings(None))
        return self.check(self.default_settings(sid).with_overrides(**fields))

    def check(self, settings: DatasetSettings) -> DatasetSettings:
        """``settings`` once every rule holds (resolved by the session's resolver, or the problem
        given directly for settings without a session); raises naming the field otherwise."""
        if settings.session_id is None:
            self._check_sessionless(settings)
        else:
            self.config(settings)
        return settings

    def _check_sessionless(self, settings: DatasetSettings) -> None:
        if DatasetSettings(None) not in self._problems:
            raise DataError("no session is configured: give session_id")
        if settings != DatasetSettings(None):
            raise DataError("crop_size_m, duration_s, noise, exclude_boxes and the intensity range can only change "
                            "for a session dataset")

    def config(self, settings: DatasetSettings) -> DatasetConfig:
        """The checked dataset (:class:`rainfall_core.dataset.DatasetConfig`) of a session's
        settings, resolved by the session's resolver (each distinct setting once). Settings
        without a session name the problem given directly: DataError (it has no frames)."""
        if settings.session_id is None:
            self._check_sessionless(settings)
            raise DataError("the service's problem was given directly: it has no frames, recordings or timelines")
        return resolver_for(self.session(settings.session_id)).resolve(settings)

    def set_view_settings(self, settings: DatasetSettings) -> None:
        """Remember the crop box / noise mode the viewer switched to (new defaults for its session)."""
        self.check(settings)
        with self._lock:
            self._view_settings[settings.session_id] = settings  # type: ignore[index]

    def features_record(self, settings: DatasetSettings) -> dict[str, Any]:
        """The dataset record (:func:`rainfall_core.model_match.dataset_record`) of the features
        ``settings`` make: what a model applied to them must have been trained on ({} for a
        problem given directly, which says nothing about how its features were made)."""
        from rainfall_core.model_match import dataset_record

        if settings.session_id is None:
            return {}
        return dataset_record(self.config(settings))

    # ---- problems (window features of a dataset) ----------------------------------------------

    def problem(self, settings: DatasetSettings) -> RegressionProblem:
        """The regression problem of ``settings`` (built from the session's bags once, then cached;
        two requests for the same dataset build it once)."""
        def build() -> RegressionProblem:
            from rainfall_core.pipeline import build_problem

            return self._build(("problem", settings), f"features ({describe_settings(settings)})", build_problem,
                               self.config(settings), workers=1 if self._isolated else None)

        return self._problems.get_or_compute(settings, build)

    def cached_problem(self, settings: DatasetSettings) -> RegressionProblem | None:
        """The problem of ``settings`` if it is in memory (None: it is not; nothing is built)."""
        return self._problems.get(settings)

    def problem_ready(self, settings: DatasetSettings) -> bool:
        """Whether the problem of ``settings`` is in memory (asking for it is cheap)."""
        return settings in self._problems

    def store_problem(self, settings: DatasetSettings, problem: RegressionProblem) -> None:
        """Register a problem built elsewhere (e.g. by `rainfall demo`) under ``settings``."""
        self._problems.put(settings, problem)

    # ---- frames and timelines ---------------------------------------------------------------

    def frame_table(self, settings: DatasetSettings, recording: str):
        """Per-frame features of one recording (the pipeline caches them on disk too)."""
        from rainfall_core.pipeline import frame_table

        cfg = self.config(settings)
        rec = cfg.session.recording(recording)

        def build():
            return self._build(("frame table", settings, recording),
                               f"features of {recording} ({describe_settings(settings)})",
                               frame_table, cfg.session, rec, cfg, workers=1)

        return self._frame_tables.get_or_compute((settings, recording), build)

    @staticmethod
    def _noise_key(settings: DatasetSettings, recording: str) -> tuple:
        """Noise frames depend on the crop box, the noise mode and the gate, not the windows."""
        return (settings.session_id, settings.crop_size_m, settings.noise, recording, *settings.gate_key())

    def noise_frames(self, settings: DatasetSettings, recording: str) -> list:
        """Cropped noise points of every frame of ``recording`` (list of ``Frame(t_s, points)``)."""
        from rainfall_core.pipeline import noise_frames

        self.recording(settings.session_id, recording)  # type: ignore[arg-type]
        cfg = self.config(settings)

        def build() -> list:
            return self._build(("noise frames", settings, recording), f"noise points of {recording}", noise_frames,
                               cfg.session, cfg.session.recording(recording), cfg)

        return self._frames.get_or_compute(self._noise_key(settings, recording), build)

    def noise_frames_ready(self, settings: DatasetSettings, recording: str) -> bool:
        """Whether the noise frames of ``recording`` are in memory (asking for them is cheap)."""
        return self._noise_key(settings, recording) in self._frames

    def raw_frame(self, session_id: str, recording: str, bag_time_ns: int) -> np.ndarray:
        """The raw cloud (structured array) of ``recording`` logged nearest to ``bag_time_ns``."""
        from rainfall_core.io.bags import cloud_times, read_cloud_at

        session = self.session(session_id)
        rec = self.recording(session_id, recording)
        times = self._raw_times.get_or_compute((session_id, recording),
                                               lambda: cloud_times(rec.bag, session.topics.cloud))
        if len(times) == 0:
            raise UnknownIdError(f"recording '{recording}' has no raw clouds on {session.topics.cloud}")
        i = int(np.clip(np.searchsorted(times, bag_time_ns), 0, len(times) - 1))
        if i > 0 and abs(int(times[i - 1]) - bag_time_ns) < abs(int(times[i]) - bag_time_ns):
            i -= 1
        return read_cloud_at(rec.bag, session.topics.cloud, int(times[i])).points

    def disdrometer(self, session_id: str, recording: str) -> DisdrometerTrace:
        """The disdrometer trace of ``recording`` (:func:`rainfall_core.timeline.disdrometer_trace`), cached."""
        from rainfall_core.timeline import disdrometer_trace

        session = self.session(session_id)
        rec = self.recording(session_id, recording)
        return self._disdro.get_or_compute((session_id, recording), lambda: disdrometer_trace(session, rec))

    def timeline(self, settings: DatasetSettings, recording: str, model: Any = None, *, model_id: str | None = None,
                 model_record: dict[str, Any] | None = None) -> RecordingTimeline:
        """The core's timeline (:func:`rainfall_core.timeline.recording_timeline`) of the whole
        ``recording``: its window features and, if ``model`` (registered as ``model_id``, trained
        on the features of ``model_record``) was trained on features made like these, its
        posterior for each (else ``mismatch`` says how they differ and there is no posterior)."""
        from rainfall_core.timeline import recording_timeline

        def compute() -> RecordingTimeline:
            table = self.frame_table(settings, recording)
            trace = self.disdrometer(settings.session_id, recording)  # type: ignore[arg-type]
            return recording_timeline(self.config(settings), table, model, trace, model_record=model_record,
                                      model_id=model_id)

        return self._timelines.get_or_compute((settings, recording, model_id), compute)

    def timeline_ready(self, settings: DatasetSettings, recording: str, model_id: str | None) -> bool:
        """Whether the timeline of ``recording`` for the model ``model_id`` is in memory."""
        return (settings, recording, model_id) in self._timelines

    # ---- heavy work off the request path -------------------------------------------------------

    def isolate_builds(self) -> None:
        """From now on, build frame tables, noise frames and problems in one low-priority worker
        process (one at a time) instead of the calling thread: the service keeps its CPU share.
        The worker sends its progress over a queue to :attr:`builds` (frames read, time left);
        a build waiting for the worker is *queued* there."""
        self._isolated = True

    def _build(self, key: tuple, what: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, progress=..., **kwargs)`` (a pipeline build) with its progress on
        :attr:`builds` under ``key``, in the worker process once isolated, else here."""
        entry = self.builds.open(key, what)
        try:
            if self._isolated:
                return self._worker.run(fn, *args, key=key, **kwargs)
            entry.start()
            # With the CLI's tqdm bars on (prepare_state) the bars report; else the board does.
            return fn(*args, progress=True if self.progress else self.builds.reporter(key), **kwargs)
        finally:
            self.builds.close(key)

    def build_progress(self, settings: DatasetSettings, recording: str | None = None) -> WorkProgress | None:
        """The progress of a build running or queued for ``settings`` (a frame table or noise frames
        of ``recording``, or the problem): what a view or request waiting for it shows."""
        def match(key: Any) -> bool:
            return (isinstance(key, tuple) and len(key) >= 2 and key[1] == settings
                    and (recording is None or key[0] == "problem" or (len(key) > 2 and key[2] == recording)))

        return self.builds.find(match)

    def start_build(self, key: tuple, fn: Callable[[], Any]) -> Future:
        """Run ``fn()`` on a background build thread, once per ``key`` while it runs (single
        flight: a second call with the same key gets the same future)."""
        with self._lock:
            fut = self._builds.get(key)
            if fut is not None:
                return fut
            fut = self._build_executor.submit(fn)
            self._builds[key] = fut
            self._build_started[key] = time.monotonic()

        def done(_f: Future) -> None:
            with self._lock:
                if self._builds.get(key) is _f:
                    del self._builds[key]
                    self._build_started.pop(key, None)

        fut.add_done_callback(done)
        return fut

    def build_elapsed_s(self, key: tuple) -> float:
        """Seconds since the background build ``key`` started (0 if none runs)."""
        with self._lock:
            t0 = self._build_started.get(key)
        return 0.0 if t0 is None else time.monotonic() - t0

    def cache_stats(self) -> list[dict[str, Any]]:
        """Entries, bytes, hits, misses, computations and evictions of the dataset caches."""
        return [c.stats() for c in (self._problems, self._frame_tables, self._frames, self._timelines, self._disdro,
                                    self._raw_times)]

    def abandon_builds(self) -> None:
        """End the build process at once (the threads waiting for it return with an error)."""
        self._worker.abandon()

    def close(self) -> None:
        """Stop the build threads (waiting for running work) and the build process."""
        self._build_executor.shutdown(wait=True, cancel_futures=True)
        self._worker.close()
