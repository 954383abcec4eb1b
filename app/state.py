"""The session state shared by the FastAPI service and the viser viewer.

One :class:`InspectorState` per process holds everything both front ends look at, in three parts
along their concerns:

- :attr:`InspectorState.datasets` (:class:`app.datasets.Datasets`): the configured sessions
  (only files inside their folders are ever read), the dataset of a request (resolved and checked
  once by the session's :class:`rainfall_core.dataset.DatasetResolver`), and the caches of what
  is built from it: the regression problems, frame tables, noise frames, disdrometer traces and
  per-recording timelines (:class:`rainfall_core.timeline.RecordingTimeline`), with the builds
  that run off the request path;
- :attr:`InspectorState.registry` (:class:`app.model_registry.ModelRegistry`): the trained models
  and which one is *active* (the one the viewer and ``/api/predict`` use by default), with their
  evaluation on the training and validation windows;
- :attr:`InspectorState.training` (:class:`app.training.Training`): the training and tuning jobs
  (one at a time on a background thread, with progress; a failed job keeps its error message and
  leaves the active model untouched).

The state itself keeps what crosses them: the timeline of a recording for a model (the
dataset's windows, the model's posterior) and the error-probability cutoff the page, the 3D view
and the live page share. Its methods are the parts' own (the routes and views call them on the
state); all of them are thread-safe (the API's worker threads, the training thread and the
viewer's playback thread call them concurrently).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np

from app.datasets import CACHE_BOUNDS, Datasets, ForbiddenPathError, UnknownIdError, slug  # re-exported here
from app.model_registry import ModelEntry, ModelNotReadyError, ModelRegistry  # re-exported here
from app.progress import WorkProgress
from app.training import Training, TrainingJob, TuneJob  # re-exported here
from rainfall_core import settings as S
from rainfall_core.dataset import DatasetConfig
from rainfall_core.evaluation import EvaluationPoints
from rainfall_core.io.session import Session
from rainfall_core.model import support_of  # re-exported here
from rainfall_core.model.modelfile import MODEL_EXTENSION
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings  # the one dataset-settings type (re-exported here)
from rainfall_core.timeline import DisdrometerTrace, RecordingTimeline

__all__ = ["InspectorState", "DatasetSettings", "ModelEntry", "TrainingJob", "TuneJob", "UnknownIdError",
           "ModelNotReadyError", "ForbiddenPathError", "SESSION_MODEL_NAME", "PDF_GRID_POINTS", "CACHE_BOUNDS",
           "pdf_grid", "support_of", "slug"]

#: Name of the model stored with a session (`rainfall serve` reuses it; `rainfall demo` writes it).
SESSION_MODEL_NAME = "model" + MODEL_EXTENSION
#: Grid points of the mixture pdf in API responses and panels (over the model support).
PDF_GRID_POINTS = 400


def pdf_grid(model: Any, n_points: int = PDF_GRID_POINTS) -> np.ndarray:
    """(G,) evenly spaced rain rates over the model's support, mm/h."""
    lo, hi = support_of(model)
    return np.linspace(lo, hi, n_points)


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
        self.datasets = Datasets(sessions, problem=problem, progress=progress)
        self.registry = ModelRegistry(self.datasets)
        self.training = Training(self.datasets, self.registry)
        self._lock = threading.Lock()
        self._cutoff = float(S.CUTOFF.default)
        self._cutoff_listeners: list[Callable[[float], None]] = []

    # ---- sessions and datasets (app.datasets) ------------------------------------------------

    @property
    def session_ids(self) -> list[str]:
        return self.datasets.session_ids

    def session(self, session_id: str) -> Session:
        return self.datasets.session(session_id)

    def recording(self, session_id: str, name: str):
        return self.datasets.recording(session_id, name)

    def resolve_in_session(self, session_id: str, relative: str) -> Path:
        return self.datasets.resolve_in_session(session_id, relative)

    def default_settings(self, session_id: str | None = None, *, manifest: bool = False) -> DatasetSettings:
        return self.datasets.default_settings(session_id, manifest=manifest)

    def request_settings(self, session_id: str | None, **fields: Any) -> DatasetSettings:
        return self.datasets.request_settings(session_id, **fields)

    def dataset_config(self, settings: DatasetSettings) -> DatasetConfig:
        return self.datasets.config(settings)

    def set_view_settings(self, settings: DatasetSettings) -> None:
        self.datasets.set_view_settings(settings)

    def features_record(self, settings: DatasetSettings) -> dict[str, Any]:
        return self.datasets.features_record(settings)

    def problem(self, settings: DatasetSettings) -> RegressionProblem:
        return self.datasets.problem(settings)

    def problem_ready(self, settings: DatasetSettings) -> bool:
        return self.datasets.problem_ready(settings)

    def store_problem(self, settings: DatasetSettings, problem: RegressionProblem) -> None:
        self.datasets.store_problem(settings, problem)

    def training_targets(self, settings: DatasetSettings) -> dict[str, Any]:
        """Where the targets of a dataset lie, for the threshold editor
        (:func:`rainfall_core.model.selection.training_targets`)."""
        from rainfall_core.model.selection import training_targets

        return training_targets(self.datasets.problem(settings))

    def frame_table(self, settings: DatasetSettings, recording: str):
        return self.datasets.frame_table(settings, recording)

    def noise_frames(self, settings: DatasetSettings, recording: str) -> list:
        return self.datasets.noise_frames(settings, recording)

    def noise_frames_ready(self, settings: DatasetSettings, recording: str) -> bool:
        return self.datasets.noise_frames_ready(settings, recording)

    def raw_frame(self, session_id: str, recording: str, bag_time_ns: int) -> np.ndarray:
        return self.datasets.raw_frame(session_id, recording, bag_time_ns)

    def disdrometer(self, session_id: str, recording: str) -> DisdrometerTrace:
        return self.datasets.disdrometer(session_id, recording)

    def isolate_builds(self) -> None:
        self.datasets.isolate_builds()

    @property
    def builds(self):
        """Progress of the feature builds running or queued now (:class:`app.progress.ProgressBoard`)."""
        return self.datasets.builds

    @property
    def _worker(self):
        return self.datasets._worker

    def build_progress(self, settings: DatasetSettings, recording: str | None = None) -> WorkProgress | None:
        return self.datasets.build_progress(settings, recording)

    def start_build(self, key: tuple, fn: Callable[[], Any]) -> Future:
        return self.datasets.start_build(key, fn)

    def build_elapsed_s(self, key: tuple) -> float:
        return self.datasets.build_elapsed_s(key)

    def cache_stats(self) -> list[dict[str, Any]]:
        """Entries, bytes, hits, misses, computations and evictions of every in-memory cache."""
        stats = self.datasets.cache_stats()
        stats.insert(1, self.registry.cache_stats())
        return stats

    # ---- models (app.model_registry) ---------------------------------------------------------

    def add_model(self, model: Any, *, settings: DatasetSettings, name: str = "", source: str = "trained",
                  train_time_s: float | None = None, activate: bool | None = None,
                  record: dict[str, Any] | None = None) -> ModelEntry:
        return self.registry.add_model(model, settings=settings, name=name, source=source,
                                       train_time_s=train_time_s, activate=activate, record=record)

    def models(self) -> list[ModelEntry]:
        return self.registry.models()

    def model(self, model_id: str | None = None) -> ModelEntry:
        return self.registry.model(model_id)

    @property
    def active_model_id(self) -> str | None:
        return self.registry.active_model_id

    def activate(self, model_id: str) -> ModelEntry:
        return self.registry.activate(model_id)

    def on_active_model_changed(self, callback: Callable[[str | None], None]) -> None:
        self.registry.on_active_model_changed(callback)

    def on_model_added(self, callback: Callable[[ModelEntry], None]) -> None:
        self.registry.on_model_added(callback)

    def load_model_file(self, session_id: str, relative: str, *, activate: bool = False) -> ModelEntry:
        return self.registry.load_model_file(session_id, relative, activate=activate)

    def add_model_file(self, path: Path, *, session_id: str, name: str, activate: bool | None = None) -> ModelEntry:
        return self.registry.add_model_file(path, session_id=session_id, name=name, activate=activate)

    dataset_extra = staticmethod(ModelRegistry.dataset_extra)

    def settings_from_model_extra(self, session_id: str, extra: dict) -> DatasetSettings:
        return self.registry.settings_from_model_extra(session_id, extra)

    def record_from_model_extra(self, session_id: str, extra: dict, model: Any) -> dict[str, Any]:
        return self.registry.record_from_model_extra(session_id, extra, model)

    def evaluation_points(self, model_id: str | None = None) -> EvaluationPoints:
        return self.registry.evaluation_points(model_id)

    def evaluation_points_ready(self, model_id: str | None = None) -> bool:
        return self.registry.evaluation_points_ready(model_id)

    def filter_at(self, cutoff: float, *, split: str = "val", model_id: str | None = None):
        return self.registry.filter_at(cutoff, split=split, model_id=model_id)

    def filter_curve(self, *, split: str = "val", model_id: str | None = None):
        return self.registry.filter_curve(split=split, model_id=model_id)

    # ---- training and tuning jobs (app.training) ---------------------------------------------

    @property
    def tune_workers(self) -> int | None:
        """Processes of a tuning job's fold fits (None: both cores; tests use 1)."""
        return self.training.tune_workers

    @tune_workers.setter
    def tune_workers(self, value: int | None) -> None:
        self.training.tune_workers = value

    def train(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
              progress: Callable[[float, str], None] | None = None, activate: bool | None = None) -> ModelEntry:
        return self.training.train(model_config, settings, name=name, progress=progress, activate=activate)

    def submit_training(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
                        activate: bool = False) -> TrainingJob:
        return self.training.submit_training(model_config, settings, name=name, activate=activate)

    def job(self, job_id: str) -> TrainingJob:
        return self.training.job(job_id)

    def jobs(self) -> list[TrainingJob]:
        return self.training.jobs()

    def submit_tuning(self, settings: DatasetSettings, tune_settings: Any = None) -> TuneJob:
        return self.training.submit_tuning(settings, tune_settings)

    def tune_job(self, job_id: str) -> TuneJob:
        return self.training.tune_job(job_id)

    def tune_jobs(self) -> list[TuneJob]:
        return self.training.tune_jobs()

    def train_tune_row(self, job_id: str, rank: int, *, name: str = "", activate: bool = False) -> TrainingJob:
        return self.training.train_tune_row(job_id, rank, name=name, activate=activate)

    # ---- timelines: a dataset's windows and a model's posterior --------------------------------

    def timeline(self, settings: DatasetSettings, recording: str, model_id: str | None = None) -> RecordingTimeline:
        """Window features of ``recording`` and the posterior of a model (the active one) for each,
        if the model was trained on features made like these (else ``mismatch`` says how they
        differ and there is no posterior)."""
        entry = self.registry.model(model_id) if (model_id or self.registry.active_model_id) else None
        if entry is None:
            return self.datasets.timeline(settings, recording)
        return self.datasets.timeline(settings, recording, entry.model, model_id=entry.id,
                                      model_record=entry.record or None)

    def timeline_ready(self, settings: DatasetSettings, recording: str, model_id: str | None = None) -> bool:
        """Whether the timeline of ``recording`` (for the model, default the active one) is in memory."""
        return self.datasets.timeline_ready(settings, recording, model_id or self.registry.active_model_id)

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

    def close(self, *, abandon_builds: bool = False) -> None:
        """Stop the training and build threads (waits for running work) and the build process.

        ``abandon_builds``: the service is going away (stopped, interrupted): the build process
        is ended at once instead of finishing a build no one will ask for (minutes on a long
        session); the build threads waiting for it return with an error."""
        if abandon_builds:
            self.datasets.abandon_builds()
        self.training.close()
        self.datasets.close()
