"""The inspector's models: the fitted models it knows, which one is *active* (the one the viewer
and ``/api/predict`` use by default), their evaluation on their dataset's windows and the model
files read from a session folder (with the dataset their ``extra["dataset"]`` states)."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.datasets import Datasets, UnknownIdError, bounded_cache
from rainfall_core.dataset import settings_of_model_extra
from rainfall_core.evaluation import EvaluationPoints, evaluation_points
from rainfall_core.settings import DatasetSettings


class ModelNotReadyError(UnknownIdError):
    """No model is active yet (``rainfall serve`` is still preparing one: the API answers 503)."""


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


class ModelRegistry:
    """The models of a service and the active one, over its :class:`app.datasets.Datasets`."""

    def __init__(self, datasets: Datasets) -> None:
        self.datasets = datasets
        self._lock = threading.RLock()
        self._models: dict[str, ModelEntry] = {}
        self._active_model_id: str | None = None
        self._active_listeners: list[Callable[[str | None], None]] = []
        self._added_listeners: list[Callable[[ModelEntry], None]] = []
        counter = itertools.count(1)
        self._next_id = lambda: f"m{next(counter)}"
        self._eval_cache = bounded_cache("evaluation")

    def add_model(self, model: Any, *, settings: DatasetSettings, name: str = "", source: str = "trained",
                  train_time_s: float | None = None, activate: bool | None = None,
                  record: dict[str, Any] | None = None) -> ModelEntry:
        """Register a fitted model, evaluate it on its dataset (if it is in memory) and (by
        default: if it is the first) make it active. ``record``: its dataset record (default: the
        record of ``settings``, with the model's feature names)."""
        if record is None:
            record = self.datasets.features_record(settings)
            names = getattr(model, "feature_names_", None)
            if record and names:
                record["features"] = [str(n) for n in names]
        metrics: dict[str, Any] = {}
        warnings: tuple[str, ...] = ()
        problem = self.datasets.cached_problem(settings)
        if problem is not None:
            from rainfall_core.evaluation import evaluate

            metrics = evaluate(model, problem)
            warnings = tuple(problem.metadata.get("warnings", ()))
        with self._lock:
            mid = self._next_id()
            entry = ModelEntry(id=mid, name=name or mid, model=model, settings=settings, source=source,
                               created_s=time.time(), train_time_s=train_time_s, metrics=metrics,
                               dataset_warnings=warnings, record=record)
            self._models[mid] = entry
            make_active = self._active_model_id is None if activate is None else activate
            listeners = list(self._added_listeners)
        for cb in listeners:  # before it becomes active: a listener learns of a model before its activation
            cb(entry)
        if make_active:
            self.activate(mid)
        return entry

    def adopt(self, entry: ModelEntry) -> None:
        """Register a model another registry made, under its own id and as it is (no evaluation,
        not made active): the 3D view process's copy of the API process's models
        (:mod:`app.view_process`). An id known already is left as it is."""
        with self._lock:
            self._models.setdefault(entry.id, entry)

    def on_model_added(self, callback: Callable[[ModelEntry], None]) -> None:
        """Call ``callback(entry)`` whenever a model is registered (before it is made active)."""
        with self._lock:
            self._added_listeners.append(callback)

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

    # ---- model files ------------------------------------------------------------------------

    def load_model_file(self, session_id: str, relative: str, *, activate: bool = False) -> ModelEntry:
        """Load a model file from inside a session folder (``relative`` to it)."""
        path = self.datasets.resolve_in_session(session_id, relative)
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
        """The dataset settings a model file says it was trained on
        (:func:`rainfall_core.dataset.settings_of_model_extra`), the session's defaults (its
        manifest's, not a viewer's) for what it does not say; a gate equal to the session's own
        keeps the session's settings (their cache keys stay the page's default settings')."""
        base = self.datasets.default_settings(session_id, manifest=True)
        return settings_of_model_extra(extra, base, base_gate=self.datasets.features_record(base))

    def record_from_model_extra(self, session_id: str, extra: dict, model: Any) -> dict[str, Any]:
        """The dataset record of a model file (:func:`rainfall_core.model_match.record_of_model_extra`):
        what its ``extra["dataset"]`` says, the session's settings for what it does not say."""
        from rainfall_core.model_match import record_of_model_extra

        base = self.datasets.default_settings(session_id, manifest=True)
        return record_of_model_extra(extra, self.datasets.features_record(base),
                                     getattr(model, "feature_names_", None))

    # ---- evaluation -------------------------------------------------------------------------

    def evaluation_points(self, model_id: str | None = None) -> EvaluationPoints:
        """Predictions of a model on every training and validation window of its dataset."""
        entry = self.model(model_id)
        return self._eval_cache.get_or_compute(
            entry.id, lambda: evaluation_points(entry.model, self.datasets.problem(entry.settings)))

    def evaluation_points_ready(self, model_id: str | None = None) -> bool:
        """Whether asking for the evaluation points of a model is cheap: they are in memory, or its
        dataset is (only the model's predictions are left to compute)."""
        entry = self.model(model_id)
        return entry.id in self._eval_cache or self.datasets.problem_ready(entry.settings)

    def filter_at(self, cutoff: float, *, split: str = "val", model_id: str | None = None):
        """RMSE and retention of the predictions whose error probability is below ``cutoff``."""
        from rainfall_core.evaluation import filter_by_error_prob

        y, pred, err = self.evaluation_points(model_id).select(split)
        return filter_by_error_prob(y, pred, err, cutoff)

    def filter_curve(self, *, split: str = "val", model_id: str | None = None):
        from rainfall_core.evaluation import retention_curve

        y, pred, err = self.evaluation_points(model_id).select(split)
        return retention_curve(y, pred, err)

    def cache_stats(self) -> dict[str, Any]:
        return self._eval_cache.stats()
