"""The session state shared by the FastAPI service and the viser viewer.

One :class:`InspectorState` per process holds everything both front ends look at:

- the configured sessions (only files inside their folders are ever read),
- the regression problems (window features) built from them, cached per dataset setting,
- the trained models and which one is *active* (the one the viewer and ``/api/predict`` use by
  default), with their evaluation on the training and validation windows,
- the training jobs (run one at a time on a background thread, with progress; a failed job keeps
  its error message and leaves the active model untouched),
- the tuning jobs (``rainfall tune``'s model selection on a dataset, on the same thread; their
  fold fits run in a process pool), whose leaderboard rows can be trained as models,
- per-recording *timelines*: the window features of a whole recording, the active model's
  posterior for every window and the disdrometer trace, which the viewer's panels follow.

Everything is computed lazily and cached in bounded LRU caches (:class:`app.cache.BoundedCache`,
bounds in ``CACHE_BOUNDS``); concurrent requests for one missing value compute it once (single
flight). All public methods are thread-safe (the API's worker threads, the training thread and the
viewer's playback thread call them concurrently).

Heavy builds (frame tables and noise frames of a new crop box, problems) run in the calling
thread, or, once :meth:`InspectorState.isolate_builds` was called (``rainfall serve`` does), in one
low-priority worker process (:mod:`app.build_worker`) so that the API and the viewer keep their
CPU share while they run; their progress (frames done, time left, or queued) is on
:attr:`InspectorState.builds`. :meth:`InspectorState.start_build` runs any of them in the
background and hands back a future (the API answers 202 with progress while it runs).
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from app.build_worker import BuildWorker
from app.cache import BoundedCache
from app.jobs import Job, JobRegistry, queue_note
from app.progress import ProgressBoard, WorkProgress, following, time_left_text
from rainfall_core import settings as S
from rainfall_core.dataset import resolver_for
from rainfall_core.errors import DataError, RainfallError
from rainfall_core.evaluation import EvaluationPoints, evaluation_points  # re-exported here
from rainfall_core.io.session import Session
from rainfall_core.model import support_of  # re-exported here
from rainfall_core.model.modelfile import MODEL_EXTENSION
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings  # the one dataset-settings type (re-exported here)

#: Name of the model stored with a session (`rainfall serve` reuses it; `rainfall demo` writes it).
SESSION_MODEL_NAME = "model" + MODEL_EXTENSION
#: Grid points of the mixture pdf in API responses and panels (over the model support).
PDF_GRID_POINTS = 400
_MiB = 1024 * 1024
#: Bounds of the state's caches: (most entries, most bytes or None). The disk caches of the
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


class ModelNotReadyError(UnknownIdError):
    """No model is active yet (``rainfall serve`` is still preparing one: the API answers 503)."""


class ForbiddenPathError(RainfallError):
    """A path outside every configured session folder (the API answers 403)."""


# --------------------------------------------------------------------------------------------
# Settings and records
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class TuneJob(Job):
    """A background model selection (:func:`rainfall_core.model.selection.tune`) on a dataset.

    ``result``: the leaderboard and fold summary (``TuneResult.to_dict()``) once done.
    """

    settings: DatasetSettings
    tune_settings: Any  # rainfall_core.model.selection.TuneSettings
    result: dict[str, Any] | None = None
    future: Future | None = field(default=None, repr=False)


@dataclass
class ModelEntry:
    """A model the service knows: its id, how it was made and its metrics."""

    id: str
    name: str
    model: Any  # rainfall_core.model.MixtureOfExperts
    settings: DatasetSettings
    source: str  # "trained" | "file" | "session"
    created_s: float
    train_time_s: float | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    #: Warnings about its dataset (the problem's ``metadata["warnings"]``, e.g. all-zero features).
    dataset_warnings: tuple[str, ...] = ()
    #: The dataset record of the features it was trained on (:mod:`rainfall_core.model_match`):
    #: what every estimate compares with the features it is applied to ({} for a problem given
    #: directly, which says nothing about how its features were made).
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def depth(self) -> int:
        return int(self.model.depth)

    @property
    def thresholds(self) -> tuple[float, ...]:
        return tuple(float(h) for h in self.model.thresholds_)


@dataclass(kw_only=True)
class TrainingJob(Job):
    """A background training run; ``model_id`` the model it registered once done."""

    model_config: Any  # rainfall_core.model.ModelConfig: the one model-settings type
    settings: DatasetSettings
    name: str = ""
    model_id: str | None = None
    future: Future | None = field(default=None, repr=False)


@dataclass(frozen=True)
class Timeline:
    """Window features of one recording and the posterior of one model for every window.

    Shapes: F frames, N windows, K gates, M experts, G pdf grid points.

    Attributes:
        frame_t_s: (F,) frame times, s.
        window_t_s: (N,) window centre times; ``window_end_s`` (N,) the time the window is complete.
        X: (N, D) window features; ``target_mmh`` (N,) window targets (NaN where invalid).
        prediction_mmh, error_prob, mean_mmh, std_mmh, band_lo_mmh, band_hi_mmh: (N,); the band is
            the 5 %..95 % quantile range of the mixture; window_lo_mmh, window_hi_mmh (N,) the
            +-max(5 %, 5 mm/h) window of the prediction the error probability is measured on.
        gate_probs: (N, K); expert_weights, expert_means_mmh, expert_stds_mmh: (N, M).
        disdro_t_s, disdro_raw_mmh: the raw disdrometer trace; disdro_filtered_mmh: filtered
            (NaN where trimmed).
        kind: (N,) ``kept`` | ``trimmed`` | ``transition`` (:data:`rainfall_core.timeline.WINDOW_KINDS`).
        mismatch: how the model's dataset differs from these settings
            (:class:`rainfall_core.model_match.Difference`); non-empty: the posterior arrays are
            NaN, the model is not applied to features it was not trained on.
    """

    session_id: str
    recording: str
    settings: DatasetSettings
    model_id: str | None
    frame_t_s: np.ndarray
    window_t_s: np.ndarray
    window_end_s: np.ndarray
    X: np.ndarray
    target_mmh: np.ndarray
    prediction_mmh: np.ndarray
    error_prob: np.ndarray
    window_lo_mmh: np.ndarray
    window_hi_mmh: np.ndarray
    mean_mmh: np.ndarray
    std_mmh: np.ndarray
    band_lo_mmh: np.ndarray
    band_hi_mmh: np.ndarray
    gate_probs: np.ndarray
    expert_weights: np.ndarray
    expert_means_mmh: np.ndarray
    expert_stds_mmh: np.ndarray
    disdro_t_s: np.ndarray
    disdro_raw_mmh: np.ndarray
    disdro_filtered_mmh: np.ndarray
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, str))
    mismatch: tuple[Any, ...] = ()

    def window_at(self, t_s: float) -> int | None:
        """Index of the newest window complete at time ``t_s`` (None before the first one)."""
        i = int(np.searchsorted(self.window_end_s, t_s, side="right")) - 1
        return i if i >= 0 else None


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def slug(text: str) -> str:
    """A URL-safe id made of ``[a-z0-9_-]``."""
    s = re.sub(r"[^a-z0-9_-]+", "-", text.lower()).strip("-")
    return s or "session"


def _new_ids(prefix: str) -> Callable[[], str]:
    counter = itertools.count(1)
    return lambda: f"{prefix}{next(counter)}"


# --------------------------------------------------------------------------------------------
# The state
# --------------------------------------------------------------------------------------------


class InspectorState:
    """Sessions, datasets, models, jobs and timelines shared by the API and the viewer.

    Args:
        sessions: the session folders the service may read (ids are slugs of their names).
        problem: optionally a regression problem given directly (no session): models can be
            trained and evaluated on it, but it has no frames or timelines.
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
        def cache(name: str) -> BoundedCache:
            entries, nbytes = CACHE_BOUNDS[name]
            return BoundedCache(name, max_entries=entries, max_bytes=nbytes)

        self._problems: BoundedCache = cache("problems")
        if problem is not None:  # given, not rebuildable: never evicted
            self._problems.put(DatasetSettings(None), problem, pinned=True)
        self._models: dict[str, ModelEntry] = {}
        self._active_model_id: str | None = None
        self._jobs: JobRegistry[TrainingJob] = JobRegistry("j", "job", UnknownIdError)
        self._tune_jobs: JobRegistry[TuneJob] = JobRegistry("t", "tuning job", UnknownIdError)
        #: Processes of a tuning job's fold fits (None: both cores; tests use 1).
        self.tune_workers: int | None = None
        self._eval_cache: BoundedCache = cache("evaluation")
        self._timelines: BoundedCache = cache("timelines")
        self._frames: BoundedCache = cache("noise frames")
        self._frame_tables: BoundedCache = cache("frame tables")
        self._disdro: BoundedCache = cache("disdrometer")
        self._raw_times: BoundedCache = cache("raw times")
        # Background builds started by the API (single flight per key) and, once isolated, the
        # low-priority process heavy builds run in.
        self._builds: dict[tuple, Future] = {}
        self._build_started: dict[tuple, float] = {}
        self._build_executor = ThreadPoolExecutor(max_workers=BUILD_THREADS, thread_name_prefix="rainfall-build")
        self._isolated = False
        #: Progress of the feature builds running or queued now, by their cache key.
        self.builds = ProgressBoard()
        self._worker = BuildWorker(self.builds)
        self._next_model_id = _new_ids("m")
        # One training at a time: the machine is small and training is CPU bound.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rainfall-train")
        self._active_listeners: list[Callable[[str | None], None]] = []
        self._settings_overrides: dict[str, DatasetSettings] = {}
        self._cutoff = float(S.CUTOFF.default)
        self._cutoff_listeners: list[Callable[[float], None]] = []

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

    def default_settings(self, session_id: str | None = None, *, manifest: bool = False) -> DatasetSettings:
        """The dataset settings used when a request does not say: the session's ``[features]``
        defaults, or the settings the viewer last switched to (``manifest``: always the former)."""
        if session_id is None:
            if not self._sessions:
                return DatasetSettings(None)
            session_id = next(iter(self._sessions))
        with self._lock:
            if session_id in self._settings_overrides and not manifest:
                return self._settings_overrides[session_id]
        return resolver_for(self.session(session_id)).default_settings(session_id)

    def validate_settings(self, settings: DatasetSettings) -> DatasetSettings:
        """Check a dataset setting; raise :class:`DataError` / :class:`UnknownIdError` naming the field."""
        if settings.session_id is None:
            if DatasetSettings(None) not in self._problems:
                raise DataError("no session is configured: give session_id")
            if settings != DatasetSettings(None):
                raise DataError("crop_size_m, duration_s, noise, exclude_boxes and the intensity range can only change "
                                "for a session dataset")
            return settings
        S.NOISE.check(settings.noise, "dataset settings")  # a request names its mode (None: the resolver's default)
        resolver_for(self.session(settings.session_id)).resolve(settings)  # every rule, in the core's resolver
        return settings

    # ---- datasets (window features) ---------------------------------------------------------

    def dataset_config(self, settings: DatasetSettings):
        """The checked dataset (``rainfall_core.dataset.DatasetConfig``) of a session dataset setting."""
        return resolver_for(self.session(settings.session_id)).resolve(settings)  # type: ignore[arg-type]

    def features_record(self, settings: DatasetSettings) -> dict[str, Any]:
        """The dataset record (:func:`rainfall_core.model_match.dataset_record`) of the features
        ``settings`` make: what a model applied to them must have been trained on ({} for a
        problem given directly)."""
        from rainfall_core.model_match import dataset_record

        if settings.session_id is None:
            return {}
        return dataset_record(self.dataset_config(settings))

    def problem(self, settings: DatasetSettings) -> RegressionProblem:
        """The regression problem of ``settings`` (built from the session's bags once, then cached;
        two requests for the same dataset build it once)."""
        settings = self.validate_settings(settings)

        def build() -> RegressionProblem:
            from rainfall_core.pipeline import build_problem

            return self._build(("problem", settings), f"features ({_describe(settings)})", build_problem,
                               self.dataset_config(settings), workers=1 if self._isolated else None)

        return self._problems.get_or_compute(settings, build)

    def problem_ready(self, settings: DatasetSettings) -> bool:
        """Whether the problem of ``settings`` is in memory (asking for it is cheap)."""
        return settings in self._problems

    def store_problem(self, settings: DatasetSettings, problem: RegressionProblem) -> None:
        """Register a problem built elsewhere (e.g. by `rainfall demo`) under ``settings``."""
        self._problems.put(settings, problem)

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
        """Entries, bytes, hits, misses, computations and evictions of every in-memory cache."""
        return [c.stats() for c in (self._problems, self._eval_cache, self._frame_tables, self._frames,
                                    self._timelines, self._disdro, self._raw_times)]

    # ---- models -----------------------------------------------------------------------------

    def add_model(self, model: Any, *, settings: DatasetSettings, name: str = "", source: str = "trained",
                  train_time_s: float | None = None, activate: bool | None = None,
                  record: dict[str, Any] | None = None) -> ModelEntry:
        """Register a fitted model, evaluate it on its dataset and (by default: if it is the first)
        make it active. ``record``: its dataset record (default: the record of ``settings``, with
        the model's feature names)."""
        if record is None:
            record = self.features_record(settings)
            names = getattr(model, "feature_names_", None)
            if record and names:
                record["features"] = [str(n) for n in names]
        metrics: dict[str, Any] = {}
        warnings: tuple[str, ...] = ()
        problem = self._problems.get(settings)
        if problem is not None:
            from rainfall_core.evaluation import evaluate

            metrics = evaluate(model, problem)
            warnings = tuple(problem.metadata.get("warnings", ()))
        with self._lock:
            mid = self._next_model_id()
            entry = ModelEntry(id=mid, name=name or mid, model=model, settings=settings, source=source,
                               created_s=time.time(), train_time_s=train_time_s, metrics=metrics,
                               dataset_warnings=warnings, record=record)
            self._models[mid] = entry
            make_active = self._active_model_id is None if activate is None else activate
        if make_active:
            self.activate(mid)
        return entry

    def models(self) -> list[ModelEntry]:
        with self._lock:
            return list(self._models.values())

    def model(self, model_id: str | None = None) -> ModelEntry:
        """The model ``model_id`` (the active one if None)."""
        with self._lock:
            if model_id is None:
                model_id = self._active_model_id
                if model_id is None:
                    raise ModelNotReadyError("no model is loaded yet")
            try:
                return self._models[model_id]
            except KeyError:
                known = ", ".join(self._models) or "none"
                raise UnknownIdError(f"unknown model '{model_id}' (known: {known})") from None

    @property
    def active_model_id(self) -> str | None:
        return self._active_model_id

    def activate(self, model_id: str) -> ModelEntry:
        entry = self.model(model_id)
        with self._lock:
            self._active_model_id = entry.id
            listeners = list(self._active_listeners)
        for cb in listeners:
            cb(entry.id)
        return entry

    def on_active_model_changed(self, callback: Callable[[str | None], None]) -> None:
        """Call ``callback(model_id)`` whenever another model becomes active (the viewer listens)."""
        with self._lock:
            self._active_listeners.append(callback)

    def load_model_file(self, session_id: str, relative: str, *, activate: bool = False) -> ModelEntry:
        """Load a model file from inside a session folder (``relative`` to it)."""
        path = self.resolve_in_session(session_id, relative)
        if not path.is_file():
            raise UnknownIdError(f"session '{session_id}' has no model file '{relative}'")
        return self.add_model_file(path, session_id=session_id, name=relative, activate=activate)

    def add_model_file(self, path: Path, *, session_id: str, name: str, activate: bool | None = None) -> ModelEntry:
        """Load the model file ``path`` and register it with the dataset settings and the record
        its ``extra["dataset"]`` states (the session's settings for what it does not state)."""
        from rainfall_core.model import load_model, read_model_metadata

        model = load_model(path)
        extra = read_model_metadata(path).get("extra", {})
        settings = self.settings_from_model_extra(session_id, extra)
        return self.add_model(model, settings=settings, name=name, source="file", activate=activate,
                              record=self.record_from_model_extra(session_id, extra, model))

    @staticmethod
    def dataset_extra(entry: ModelEntry) -> dict[str, Any]:
        """What a model file of ``entry`` stores as ``extra["dataset"]``: its settings and its
        complete dataset record (crop box, z range, sampling, noise, gate, features)."""
        return {**entry.settings.as_dict(), "step_s": entry.settings.step_s, **entry.record}

    def settings_from_model_extra(self, session_id: str, extra: dict) -> DatasetSettings:
        """The dataset settings a model file says it was trained on (its ``extra["dataset"]``),
        falling back to the session's defaults (its manifest's, not a viewer's) for what it does not say."""
        base = self.default_settings(session_id, manifest=True)
        ds = extra.get("dataset", {}) if isinstance(extra, dict) else {}
        if not isinstance(ds, dict):
            return base
        try:
            settings = replace(base, crop_size_m=float(ds.get("crop_size_m", base.crop_size_m)),
                               duration_s=float(ds.get("duration_s", base.duration_s)),
                               step_s=float(ds.get("step_s", base.step_s)), noise=str(ds.get("noise", base.noise)))
        except (TypeError, ValueError):
            return base
        # The gate only when the file states one that is not the session's own (the cache keys of
        # the session's gate stay those of the page's default settings).
        gate = {k: ds[k] for k in ("exclude_boxes", "intensity_min", "intensity_max") if k in ds}
        if gate:
            session_record = self.features_record(base)
            if any(gate[k] != session_record.get(k) for k in gate):
                try:
                    settings = replace(settings, **gate)
                except (RainfallError, TypeError, ValueError):
                    return settings
        return settings

    def record_from_model_extra(self, session_id: str, extra: dict, model: Any) -> dict[str, Any]:
        """The dataset record of a model file (:func:`rainfall_core.model_match.record_of_model_extra`):
        what its ``extra["dataset"]`` says, the session's settings for what it does not say."""
        from rainfall_core.model_match import record_of_model_extra

        return record_of_model_extra(extra, self.features_record(self.default_settings(session_id, manifest=True)),
                                     getattr(model, "feature_names_", None))

    # ---- training ---------------------------------------------------------------------------

    def train(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
              progress: Callable[[float, str], None] | None = None, activate: bool | None = None) -> ModelEntry:
        """Build (or reuse) the dataset, fit the model of ``model_config`` (a
        :class:`rainfall_core.model.ModelConfig`) and register it; runs in the calling thread."""
        report = progress or (lambda fraction, stage: None)
        model = model_config.build()  # settings checked before the dataset is built
        # The features dominate when they must be built (frames read, time left, from the build's
        # progress, in the worker process too); the fit is a few nodes.
        fit_from = 0.05 if self.problem_ready(settings) else 0.8
        report(0.0, "building features")
        with following(lambda: self.build_progress(settings),
                       lambda p: report(fit_from * p.fraction, f"building {p.text()}")):
            problem = self.problem(settings)
        report(fit_from, "training")
        t0 = time.perf_counter()
        model.fit(problem.X_train, problem.y_train, feature_names=list(problem.feature_names),
                  progress=_FitProgress(lambda f, stage: report(fit_from + (0.95 - fit_from) * f, stage)))
        train_time_s = time.perf_counter() - t0
        report(0.95, "evaluating")
        entry = self.add_model(model, settings=settings, name=name, source="trained",
                               train_time_s=train_time_s, activate=activate)
        report(1.0, "done")
        return entry

    def submit_training(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
                        activate: bool = False) -> TrainingJob:
        """Queue training ``model_config`` on ``settings`` on the training thread; return its job at once."""
        self.validate_settings(settings)
        model_config.build()  # a bad tree fails the request, not the job
        with self._lock:  # the queue note and the new job together (one at a time)
            note = self._queue_note()
            job = self._jobs.add(lambda jid: TrainingJob(id=jid, model_config=model_config, settings=settings,
                                                         name=name, stage=note))
        job.future = self._executor.submit(self._run_job, job, activate)
        return job

    def _queue_note(self) -> str:
        """The stage of a job submitted now: training and tuning share one thread (one at a time)."""
        return queue_note([*self._jobs.all(), *self._tune_jobs.all()])

    def _run_job(self, job: TrainingJob, activate: bool) -> None:
        def work() -> None:
            entry = self.train(job.model_config, job.settings, name=job.name, progress=job.report, activate=activate)
            job.model_id = entry.id

        job.run(work)

    # ---- tuning (model selection) -----------------------------------------------------------

    def submit_tuning(self, settings: DatasetSettings, tune_settings: Any = None) -> TuneJob:
        """Queue a model selection on ``settings``' training windows; returns its job at once."""
        from rainfall_core.model.selection import TuneSettings

        self.validate_settings(settings)
        tune_settings = tune_settings or TuneSettings()
        if tune_settings.workers is None and self.tune_workers is not None:
            tune_settings = replace(tune_settings, workers=self.tune_workers)
        with self._lock:  # the queue note and the new job together (one at a time)
            note = self._queue_note()
            job = self._tune_jobs.add(lambda jid: TuneJob(id=jid, settings=settings, tune_settings=tune_settings,
                                                          stage=note))
        job.future = self._executor.submit(self._run_tune_job, job)
        return job

    def _run_tune_job(self, job: TuneJob) -> None:
        from rainfall_core.model.selection import tune

        def work() -> None:
            job.stage = "building features"

            def follow(p: WorkProgress) -> None:
                job.stage = f"building {p.text()}"

            with following(lambda: self.build_progress(job.settings), follow):
                problem = self.problem(job.settings)
            job.stage = "cross-validating"
            t0 = time.monotonic()

            def progress(done: int, total: int, message: str) -> None:
                fraction = max(job.progress, min(1.0, done / max(1, total)))
                job.report(fraction, f"{message} · {done} / {total} fold fits{time_left_text(t0, fraction)}")

            job.result = tune(problem, settings=job.tune_settings, progress=progress).to_dict()

        job.run(work)

    def tune_job(self, job_id: str) -> TuneJob:
        return self._tune_jobs.get(job_id)

    def tune_jobs(self) -> list[TuneJob]:
        return self._tune_jobs.all()

    def train_tune_row(self, job_id: str, rank: int, *, name: str = "", activate: bool = False) -> TrainingJob:
        """Queue training of row ``rank`` (1 = best) of a finished tuning job's leaderboard on its dataset."""
        job = self.tune_job(job_id)
        if job.status != "done" or job.result is None:
            raise DataError(f"tuning job '{job_id}' is {job.status}: its leaderboard is not ready")
        rows = job.result["leaderboard"]
        if not 1 <= rank <= len(rows):
            raise UnknownIdError(f"tuning job '{job_id}' has rows 1..{len(rows)}, not {rank}")
        row = rows[rank - 1]
        if row.get("error"):
            raise DataError(f"row {rank} of tuning job '{job_id}' failed in cross-validation: {row['error']}")
        from rainfall_core.model import ModelConfig

        config = ModelConfig(degree=int(row["degree"]), prior=tuple(float(v) for v in row["prior"]),  # type: ignore[arg-type]
                             source=f"tuning job '{job_id}' row {rank}")
        config = config.with_tree(int(row["depth"]), [float(h) for h in row["thresholds"]])
        return self.submit_training(config, job.settings, name=name or f"{job_id} #{rank}", activate=activate)

    def training_targets(self, settings: DatasetSettings) -> dict[str, Any]:
        """Where the targets of a dataset lie, for the threshold editor
        (:func:`rainfall_core.model.selection.training_targets`)."""
        from rainfall_core.model.selection import training_targets

        return training_targets(self.problem(settings))

    def job(self, job_id: str) -> TrainingJob:
        return self._jobs.get(job_id)

    def jobs(self) -> list[TrainingJob]:
        return self._jobs.all()

    # ---- evaluation -------------------------------------------------------------------------

    def evaluation_points(self, model_id: str | None = None) -> EvaluationPoints:
        """Predictions of a model on every training and validation window of its dataset."""
        entry = self.model(model_id)

        return self._eval_cache.get_or_compute(
            entry.id, lambda: evaluation_points(entry.model, self.problem(entry.settings)))

    def evaluation_points_ready(self, model_id: str | None = None) -> bool:
        """Whether asking for the evaluation points of a model is cheap: they are in memory, or its
        dataset is (only the model's predictions are left to compute)."""
        entry = self.model(model_id)
        return entry.id in self._eval_cache or self.problem_ready(entry.settings)

    def filter_at(self, cutoff: float, *, split: str = "val", model_id: str | None = None):
        """RMSE and retention of the predictions whose error probability is below ``cutoff``."""
        from rainfall_core.evaluation import filter_by_error_prob

        y, pred, err = self.evaluation_points(model_id).select(split)
        return filter_by_error_prob(y, pred, err, cutoff)

    def filter_curve(self, *, split: str = "val", model_id: str | None = None):
        from rainfall_core.evaluation import retention_curve

        y, pred, err = self.evaluation_points(model_id).select(split)
        return retention_curve(y, pred, err)

    # ---- frames and timelines ---------------------------------------------------------------

    def frame_table(self, settings: DatasetSettings, recording: str):
        """Per-frame features of one recording (the pipeline caches them on disk too)."""
        from rainfall_core.pipeline import frame_table

        session = self.session(settings.session_id)  # type: ignore[arg-type]
        rec = session.recording(recording)

        def build():
            return self._build(("frame table", settings, recording), f"features of {recording} ({_describe(settings)})",
                               frame_table, session, rec, self.dataset_config(settings), workers=1)

        return self._frame_tables.get_or_compute((settings, recording), build)

    def noise_frames(self, settings: DatasetSettings, recording: str) -> list:
        """Cropped noise points of every frame of ``recording`` (list of ``Frame(t_s, points)``)."""
        self.recording(settings.session_id, recording)  # type: ignore[arg-type]
        key = (settings.session_id, settings.crop_size_m, settings.noise, recording, *settings.gate_key())
        from rainfall_core.pipeline import noise_frames

        session = self.session(settings.session_id)  # type: ignore[arg-type]
        rec = session.recording(recording)

        def build() -> list:
            return self._build(("noise frames", settings, recording), f"noise points of {recording}", noise_frames,
                               session, rec, self.dataset_config(settings))

        return self._frames.get_or_compute(key, build)

    def noise_frames_ready(self, settings: DatasetSettings, recording: str) -> bool:
        """Whether the noise frames of ``recording`` are in memory (asking for them is cheap)."""
        key = (settings.session_id, settings.crop_size_m, settings.noise, recording, *settings.gate_key())
        return key in self._frames

    def timeline_ready(self, settings: DatasetSettings, recording: str, model_id: str | None = None) -> bool:
        """Whether the timeline of ``recording`` (for the model, default the active one) is in memory."""
        mid = model_id or self._active_model_id
        return (settings, recording, mid) in self._timelines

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

    def disdrometer(self, session_id: str, recording: str):
        """The disdrometer trace of ``recording`` (:func:`rainfall_core.timeline.disdrometer_trace`), cached."""
        from rainfall_core.timeline import disdrometer_trace

        session = self.session(session_id)
        rec = self.recording(session_id, recording)
        return self._disdro.get_or_compute((session_id, recording), lambda: disdrometer_trace(session, rec))

    def timeline(self, settings: DatasetSettings, recording: str, model_id: str | None = None) -> Timeline:
        """Window features of ``recording`` and the posterior of a model (the active one) for each,
        if the model was trained on features made like these (else ``Timeline.mismatch`` says how
        they differ and there is no posterior)."""
        settings = self.validate_settings(settings)
        entry = self.model(model_id) if (model_id or self._active_model_id) else None
        key = (settings, recording, entry.id if entry else None)
        return self._timelines.get_or_compute(key, lambda: self._compute_timeline(settings, recording, entry))

    def _compute_timeline(self, settings: DatasetSettings, recording: str, entry: ModelEntry | None) -> Timeline:
        """The core's timeline (:func:`rainfall_core.timeline.recording_timeline`: the windows of
        the problem files) of the whole recording, labelled with the settings and model."""
        from rainfall_core.timeline import recording_timeline

        table = self.frame_table(settings, recording)
        trace = self.disdrometer(settings.session_id, recording)  # type: ignore[arg-type]
        core = recording_timeline(self.dataset_config(settings), table, entry.model if entry else None, trace,
                                  model_record=entry.record if entry and entry.record else None)
        return Timeline(session_id=settings.session_id, recording=recording, settings=settings,  # type: ignore[arg-type]
                        model_id=entry.id if entry else None, frame_t_s=core.frame_t_s,
                        window_t_s=core.window_t_s, window_end_s=core.window_end_s, X=core.X,
                        target_mmh=core.target_mmh, **core.posterior, disdro_t_s=core.trace.t_s,
                        disdro_raw_mmh=core.trace.raw_mmh, disdro_filtered_mmh=core.trace.filtered_mmh,
                        kind=core.kind, mismatch=core.mismatch)

    # ---- the shared error-probability cutoff -----------------------------------------------

    @property
    def cutoff(self) -> float:
        """The error-probability cutoff the page's filter, the 3D view and the live page share
        (default :data:`rainfall_core.settings.CUTOFF`): an estimate at or above it is shown as
        uncertain (:func:`rainfall_core.evaluation.kept_by_cutoff`)."""
        return self._cutoff

    def set_cutoff(self, cutoff: float) -> float:
        """Set the shared cutoff (the rule of :data:`rainfall_core.settings.CUTOFF`; ConfigError
        otherwise) and tell the listeners (the 3D views)."""
        value = float(S.CUTOFF.check(cutoff, "cutoff"))
        with self._lock:
            changed, self._cutoff = value != self._cutoff, value
            listeners = list(self._cutoff_listeners)
        if changed:
            for cb in listeners:
                cb(value)
        return value

    def on_cutoff_changed(self, callback: Callable[[float], None]) -> None:
        """Call ``callback(cutoff)`` whenever the shared cutoff changes."""
        with self._lock:
            self._cutoff_listeners.append(callback)

    def set_view_settings(self, settings: DatasetSettings) -> None:
        """Remember the crop box / noise mode the viewer switched to (new defaults for its session)."""
        settings = self.validate_settings(settings)
        with self._lock:
            self._settings_overrides[settings.session_id] = settings  # type: ignore[index]

    def close(self, *, abandon_builds: bool = False) -> None:
        """Stop the training and build threads (waits for running work) and the build process.

        ``abandon_builds``: the service is going away (stopped, interrupted): the build process
        is ended at once instead of finishing a build no one will ask for (minutes on a long
        session); the build threads waiting for it return with an error."""
        if abandon_builds:
            self._worker.abandon()
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._build_executor.shutdown(wait=True, cancel_futures=True)
        self._worker.close()


def _describe(settings: DatasetSettings) -> str:
    """``10 m box, 10 s windows, noise none`` (for progress texts)."""
    return f"{settings.crop_size_m:g} m box, {settings.duration_s:g} s windows, noise {settings.noise}"


def pdf_grid(model: Any, n_points: int = PDF_GRID_POINTS) -> np.ndarray:
    """(G,) evenly spaced rain rates over the model's support, mm/h."""
    lo, hi = support_of(model)
    return np.linspace(lo, hi, n_points)


class _FitProgress:
    """Adapter from the model's ``progress(done, total, message)`` to a job's (fraction, stage):
    ``training: gate 2 · 3 / 8 nodes, ~2 s left``."""

    def __init__(self, report: Callable[[float, str], None]) -> None:
        self._report = report
        self._t0 = time.monotonic()

    def __call__(self, done: int, total: int, message: str = "") -> None:
        fraction = float(done) / max(1, int(total))
        self._report(fraction, f"training{': ' + message if message else ''} · {done} / {total} nodes"
                               f"{time_left_text(self._t0, fraction)}")
