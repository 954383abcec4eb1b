"""The inspector's training and tuning jobs.

Training jobs fit a model on a dataset and register it (:class:`app.model_registry.ModelRegistry`);
tuning jobs run ``rainfall tune``'s model selection on a dataset (their fold fits in a process
pool), whose leaderboard rows can be trained as models. Both run one at a time on one background
thread (the machine is small and training is CPU bound), with progress; a failed job keeps its
error message and leaves the active model untouched (:class:`app.jobs.Job`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

from app.datasets import Datasets, UnknownIdError
from app.jobs import Job, JobRegistry, queue_note
from app.model_registry import ModelEntry, ModelRegistry
from app.progress import WorkProgress, following, time_left_text
from rainfall_core.errors import DataError
from rainfall_core.settings import DatasetSettings


@dataclass(kw_only=True)
class TrainingJob(Job):
    """A background training run; ``model_id`` the model it registered once done."""

    model_config: Any  # rainfall_core.model.ModelConfig: the one model-settings type
    settings: DatasetSettings
    name: str = ""
    model_id: str | None = None
    future: Future | None = field(default=None, repr=False)


@dataclass(kw_only=True)
class TuneJob(Job):
    """A background model selection (:func:`rainfall_core.model.selection.tune`) on a dataset.

    ``result``: the leaderboard and fold summary (``TuneResult.to_dict()``) once done.
    """

    settings: DatasetSettings
    tune_settings: Any  # rainfall_core.model.selection.TuneSettings
    result: dict[str, Any] | None = None
    future: Future | None = field(default=None, repr=False)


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


class Training:
    """Training and tuning jobs on the datasets of ``datasets``, registering into ``registry``."""

    def __init__(self, datasets: Datasets, registry: ModelRegistry) -> None:
        self.datasets = datasets
        self.registry = registry
        self._jobs: JobRegistry[TrainingJob] = JobRegistry("j", "job", UnknownIdError)
        self._tune_jobs: JobRegistry[TuneJob] = JobRegistry("t", "tuning job", UnknownIdError)
        #: Processes of a tuning job's fold fits (None: both cores; tests use 1).
        self.tune_workers: int | None = None
        # One training at a time: the machine is small and training is CPU bound.
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rainfall-train")
        self._lock = threading.Lock()

    def _problem(self, settings: DatasetSettings, follow: Callable[[WorkProgress], None]):
        """The problem of ``settings``, with the progress of its build (if it builds) to ``follow``."""
        with following(lambda: self.datasets.build_progress(settings), follow):
            return self.datasets.problem(settings)

    def train(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
              progress: Callable[[float, str], None] | None = None, activate: bool | None = None) -> ModelEntry:
        """Build (or reuse) the dataset, fit the model of ``model_config`` (a
        :class:`rainfall_core.model.ModelConfig`) and register it; runs in the calling thread."""
        report = progress or (lambda fraction, stage: None)
        model = model_config.build()  # settings checked before the dataset is built
        # The features dominate when they must be built (frames read, time left, from the build's
        # progress, in the worker process too); the fit is a few nodes.
        fit_from = 0.05 if self.datasets.problem_ready(settings) else 0.8
        report(0.0, "building features")
        problem = self._problem(settings, lambda p: report(fit_from * p.fraction, f"building {p.text()}"))
        report(fit_from, "training")
        t0 = time.perf_counter()
        model.fit(problem.X_train, problem.y_train, feature_names=list(problem.feature_names),
                  progress=_FitProgress(lambda f, stage: report(fit_from + (0.95 - fit_from) * f, stage)))
        train_time_s = time.perf_counter() - t0
        report(0.95, "evaluating")
        entry = self.registry.add_model(model, settings=settings, name=name, source="trained",
                                        train_time_s=train_time_s, activate=activate)
        report(1.0, "done")
        return entry

    def submit_training(self, model_config: Any, settings: DatasetSettings, *, name: str = "",
                        activate: bool = False) -> TrainingJob:
        """Queue training ``model_config`` on ``settings`` on the training thread; return its job at
        once (bad settings or a bad tree fail the request, not the job)."""
        self.datasets.check(settings)
        model_config.build()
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

    def job(self, job_id: str) -> TrainingJob:
        return self._jobs.get(job_id)

    def jobs(self) -> list[TrainingJob]:
        return self._jobs.all()

    # ---- tuning (model selection) -----------------------------------------------------------

    def submit_tuning(self, settings: DatasetSettings, tune_settings: Any = None) -> TuneJob:
        """Queue a model selection on ``settings``' training windows; returns its job at once."""
        from rainfall_core.model.selection import TuneSettings

        self.datasets.check(settings)
        tune_settings = tune_settings or TuneSettings()
        if tune_settings.workers is None and self.tune_workers is not None:
            tune_settings = replace(tune_settings, workers=self.tune_workers)
        with self._lock:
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

            problem = self._problem(job.settings, follow)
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

    def close(self) -> None:
        """Stop the training thread (waiting for the running job; queued ones are cancelled)."""
        self._executor.shutdown(wait=True, cancel_futures=True)
