"""Conversions between the shared state's records and the API's response models."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from app.server import schemas
from app.state import DatasetSettings, InspectorState, ModelEntry, TrainingJob


def floats(values: Iterable[float]) -> list[float]:
    """Plain Python floats of a sequence or array (numpy's tolist is the fast path)."""
    return np.asarray(values if isinstance(values, np.ndarray) else list(values), dtype=float).ravel().tolist()


def optional_floats(values: Iterable[float]) -> list[float | None]:
    """NaN becomes null (JSON has no NaN)."""
    return [None if not math.isfinite(v) else float(v) for v in values]


def settings_model(s: DatasetSettings) -> schemas.DatasetSettingsModel:
    return schemas.DatasetSettingsModel(**s.as_dict())


def model_info(state: InspectorState, entry: ModelEntry) -> schemas.ModelInfo:
    return schemas.ModelInfo(
        id=entry.id, name=entry.name, active=entry.id == state.active_model_id, source=entry.source,
        depth=entry.depth, thresholds_mmh=floats(entry.thresholds), degree=int(getattr(entry.model, "degree", 2)),
        feature_names=[str(n) for n in (getattr(entry.model, "feature_names_", None) or [])],
        dataset=settings_model(entry.settings), created_s=entry.created_s, train_time_s=entry.train_time_s,
        metrics=json_safe({split: block["metrics"] for split, block in entry.metrics.items()
                            if split in ("train", "val") and block}),
        warnings=[w for w in (getattr(entry.model, "support_warning", None),) if w],
        details=dataset_details(state, entry))


def job_info(job: TrainingJob) -> schemas.JobInfo:
    return schemas.JobInfo(
        id=job.id, status=job.status, progress=round(job.progress, 4), stage=job.stage, error=job.error,
        model_id=job.model_id, depth=job.model_config.depth, thresholds_mmh=floats(job.model_config.tree_thresholds),
        dataset=settings_model(job.settings), created_s=job.created_s, finished_s=job.finished_s)


def json_safe(value):
    """Metrics dicts may hold numpy scalars or NaN: make them plain JSON values."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
