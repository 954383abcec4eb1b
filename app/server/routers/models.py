"""``/api/models`` and ``/api/jobs``: trained models, background training, model files.

Training runs on the state's training thread; ``POST /api/models`` answers 202 with the job at
once and ``GET /api/jobs/{id}`` reports its progress. A failed job keeps its error message and the
active model keeps serving.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from app.server import schemas
from app.server.convert import job_info, model_info
from app.server.deps import ModelDep, StateDep
from app.state import DatasetSettings, ForbiddenPathError, InspectorState, UnknownIdError
from rainfall_core.errors import DataError, RainfallError
from rainfall_core.jsonable import jsonable
from rainfall_core.model import ModelConfig

router = APIRouter(tags=["models"])


def train_request(state: InspectorState, req: schemas.TrainRequest) -> tuple[ModelConfig, DatasetSettings]:
    """Turn a request into a validated model config and dataset (DataError names the field at fault)."""
    if req.thresholds is None:
        from rainfall_core.model import default_thresholds

        thresholds = tuple(float(h) for h in default_thresholds(req.depth))
    else:  # level order, checked by the schema with the core's rule
        thresholds = tuple(float(h) for h in req.thresholds)
    settings = state.request_settings(req.session_id, **req.overrides())
    return ModelConfig(source="the training request").with_tree(req.depth, thresholds), settings


@router.get("/api/models", response_model=list[schemas.ModelInfo], summary="List the models")
def list_models(state: StateDep) -> list[schemas.ModelInfo]:
    return [model_info(state, e) for e in state.models()]


@router.post("/api/models", response_model=schemas.JobInfo, status_code=status.HTTP_202_ACCEPTED,
             summary="Train a model in the background (returns the job)")
def train_model(req: schemas.TrainRequest, state: StateDep) -> schemas.JobInfo:
    config, settings = train_request(state, req)
    job = state.submit_training(config, settings, name=req.name, activate=req.activate)
    return job_info(job)


@router.post("/api/models/import", response_model=schemas.ModelInfo, summary="Load a model file of a session")
def import_model(req: schemas.ImportModelRequest, state: StateDep) -> schemas.ModelInfo:
    try:
        entry = state.load_model_file(req.session_id, req.path, activate=req.activate)
    except (UnknownIdError, ForbiddenPathError):
        raise  # 404 / 403 with their own message
    except RainfallError as exc:
        raise DataError(f"model file '{req.path}' of session '{req.session_id}': {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a crafted file may make any library raise; a 422, not a 500
        raise DataError(f"model file '{req.path}' of session '{req.session_id}' cannot be read: "
                        f"{type(exc).__name__}: {exc}") from None
    return model_info(state, entry)


@router.get("/api/models/{model_id}", response_model=schemas.ModelInfo, summary="One model ('active' allowed)")
def get_model(entry: ModelDep, state: StateDep) -> schemas.ModelInfo:
    return model_info(state, entry)


@router.get("/api/models/{model_id}/metrics",
            summary="Scores on train and val: rainfall_core.evaluation.evaluate (per split metrics, retention, "
                    "calibration)")
def get_metrics(entry: ModelDep) -> dict:
    return jsonable(entry.metrics)


@router.post("/api/models/{model_id}/activate", response_model=schemas.ModelInfo,
             summary="Make a model the one the viewer and predict use by default")
def activate_model(entry: ModelDep, state: StateDep) -> schemas.ModelInfo:
    return model_info(state, state.activate(entry.id))


@router.post("/api/models/{model_id}/retrain", response_model=schemas.JobInfo, status_code=status.HTTP_202_ACCEPTED,
             summary="Train this model's tree (depth, thresholds, degree, prior) on other features")
def retrain_model(entry: ModelDep, req: schemas.RetrainRequest, state: StateDep) -> schemas.JobInfo:
    """What fixes a mismatch (409 of an estimate): the same tree trained with the settings of the
    features it is to be applied to."""
    from app.model_match import train_matching

    settings = state.request_settings(req.session_id, **req.overrides())
    return job_info(train_matching(state, settings, entry.id, activate=req.activate, name=req.name))


@router.get("/api/jobs", response_model=list[schemas.JobInfo], summary="List the training jobs")
def list_jobs(state: StateDep) -> list[schemas.JobInfo]:
    return [job_info(j) for j in state.jobs()]


@router.get("/api/jobs/{job_id}", response_model=schemas.JobInfo, summary="Progress or error of a job")
def get_job(job_id: str, state: StateDep) -> schemas.JobInfo:
    return job_info(state.job(job_id))
