"""Conversions between the shared state's records and the API's response models."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from app.server import schemas
from app.state import DatasetSettings, InspectorState, ModelEntry, TrainingJob
from rainfall_core import settings as S
from rainfall_core.jsonable import jsonable


def floats(values: Iterable[float]) -> list[float]:
    """Plain Python floats of a sequence or array (numpy's tolist is the fast path)."""
    return np.asarray(values if isinstance(values, np.ndarray) else list(values), dtype=float).ravel().tolist()


def settings_model(s: DatasetSettings) -> schemas.DatasetSettingsModel:
    return schemas.DatasetSettingsModel(**s.as_dict())


def model_info(state: InspectorState, entry: ModelEntry) -> schemas.ModelInfo:
    return schemas.ModelInfo(
        id=entry.id, name=entry.name, active=entry.id == state.active_model_id, source=entry.source,
        depth=entry.depth, thresholds_mmh=floats(entry.thresholds), degree=int(getattr(entry.model, "degree", 2)),
        feature_names=[str(n) for n in (getattr(entry.model, "feature_names_", None) or [])],
        dataset=settings_model(entry.settings), created_s=entry.created_s, train_time_s=entry.train_time_s,
        metrics=jsonable({split: block["metrics"] for split, block in entry.metrics.items()
                            if split in ("train", "val") and block}),
        truth=jsonable({split: block["truth"] for split, block in entry.metrics.items()
                         if split in ("train", "val") and block and "truth" in block}),
        reference=jsonable({split: block["reference"] for split, block in entry.metrics.items()
                             if split in ("train", "val") and block and "reference" in block}),
        warnings=[w for w in (getattr(entry.model, "support_warning", None), *entry.dataset_warnings) if w],
        details=dataset_details(state, entry))


def gate_info(gate) -> schemas.PointGateInfo:
    return schemas.PointGateInfo(exclude_boxes=[b.as_list() for b in gate.exclusions],
                                 intensity_range=None if gate.intensity_range is None else floats(gate.intensity_range))


def dataset_details(state: InspectorState, entry: ModelEntry) -> schemas.DatasetDetails | None:
    """Crop box, z range, sampling, step, noise mode, exclusions and window counts of a model's
    dataset (None for a problem given without a session)."""
    if entry.settings.session_id is None:
        return None
    r = entry.record or state.features_record(entry.settings)  # what it was trained on (a file says so itself)

    def n(split: str) -> int | None:  # from the metrics block of the one scoring schema; None: not evaluated
        m = (entry.metrics or {}).get(split)
        return int(m["metrics"]["n"]) if isinstance(m, dict) and "metrics" in m else None

    lo, hi = r.get("intensity_min"), r.get("intensity_max")
    gate = schemas.PointGateInfo(exclude_boxes=[list(map(float, b)) for b in r.get("exclude_boxes") or []],
                                 intensity_range=None if lo is None and hi is None else
                                 [float(lo if lo is not None else S.INTENSITY_MIN.minimum or 0.0),
                                  float(hi if hi is not None else S.INTENSITY_MAX.maximum or 255.0)])
    return schemas.DatasetDetails(crop_size_m=r["crop_size_m"], z_min_m=r["z_min_m"], z_max_m=r["z_max_m"],
                                  duration_s=r["duration_s"], step_s=r["step_s"], noise=r["noise"], gate=gate,
                                  windows_train=n("train"), windows_val=n("val"),
                                  features=list(r.get("features") or []))


def job_info(job: TrainingJob) -> schemas.JobInfo:
    return schemas.JobInfo(
        id=job.id, status=job.status, progress=round(job.progress, 4), stage=job.stage, error=job.error,
        model_id=job.model_id, depth=job.model_config.depth, thresholds_mmh=floats(job.model_config.tree_thresholds),
        dataset=settings_model(job.settings), created_s=job.created_s, finished_s=job.finished_s)
