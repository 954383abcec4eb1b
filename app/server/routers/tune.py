"""``/api/tune``: model selection as a background job (the page's *Suggest a tree*), training a
leaderboard row, and ``/api/targets``: where a dataset's training targets lie.

A tuning job runs ``rainfall tune``'s grouped cross-validation on the state's training thread
(the fold fits in a process pool); ``GET /api/tune/{id}`` reports progress and, once done, the
leaderboard. ``POST /api/tune/{id}/rows/{rank}/train`` queues an ordinary training job (see
``/api/jobs``) with that row's depth, thresholds, degree and prior.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from fastapi import APIRouter, Request, Response, status

from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import floats, job_info, settings_model
from app.server.deps import DatasetDep, StateDep
from app.state import TuneJob

router = APIRouter(tags=["tune"])


def tune_job_info(job: TuneJob) -> schemas.TuneJobInfo:
    r = job.result or {}
    rows = [schemas.LeaderboardRow(
        rank=i, depth=row["depth"], thresholds_mmh=row["thresholds"], degree=row["degree"], prior=row["prior"],
        prior_name=row["prior_name"], origin=row["origin"], rmse_mmh=row["rmse"], mae_mmh=row["mae"], lpd=row["lpd"],
        rmse_25_mmh=row["rmse_25"], retention_25=row["retention_25"], elbo=row["elbo"], fit_s=row["fit_s"],
        error=row["error"]) for i, row in enumerate(r.get("leaderboard", []), start=1)]
    return schemas.TuneJobInfo(
        id=job.id, status=job.status, progress=round(job.progress, 4), stage=job.stage, error=job.error,
        dataset=settings_model(job.settings), created_s=job.created_s, finished_s=job.finished_s,
        metric=r.get("metric", job.tune_settings.metric), folds=r.get("folds"), elapsed_s=r.get("elapsed_s"),
        budget_hit=r.get("budget_hit"), leaderboard=rows)


@router.post("/api/tune", response_model=schemas.TuneJobInfo, status_code=status.HTTP_202_ACCEPTED,
             summary="Suggest a tree: model selection by grouped cross-validation (returns the job)")
def start_tune(req: schemas.TuneRequest, state: StateDep) -> schemas.TuneJobInfo:
    from rainfall_core.model.selection import TuneSettings

    settings = state.request_settings(req.session_id, **req.overrides())
    changes: dict[str, Any] = {k: v for k, v in (("depths", req.depths), ("degrees", req.degrees),
                                                 ("metric", req.metric), ("budget_s", req.budget_s)) if v is not None}
    if "depths" in changes:
        changes["depths"] = tuple(changes["depths"])
    if "degrees" in changes:
        changes["degrees"] = tuple(changes["degrees"])
    tune_settings = replace(TuneSettings(), **changes)
    return tune_job_info(state.submit_tuning(settings, tune_settings))


@router.get("/api/tune", response_model=list[schemas.TuneJobInfo], summary="List the tuning jobs")
def list_tune(state: StateDep) -> list[schemas.TuneJobInfo]:
    return [tune_job_info(j) for j in state.tune_jobs()]


@router.get("/api/tune/{job_id}", response_model=schemas.TuneJobInfo, summary="Progress or leaderboard of a tuning job")
def get_tune(job_id: str, state: StateDep) -> schemas.TuneJobInfo:
    return tune_job_info(state.tune_job(job_id))


@router.post("/api/tune/{job_id}/rows/{rank}/train", response_model=schemas.JobInfo,
             status_code=status.HTTP_202_ACCEPTED, summary="Train a leaderboard row (returns the training job)")
def train_row(job_id: str, rank: int, req: schemas.TrainRowRequest, state: StateDep) -> schemas.JobInfo:
    return job_info(state.train_tune_row(job_id, rank, name=req.name, activate=req.activate))


@router.get("/api/targets", response_model=schemas.TargetsResponse,
            responses={202: {"description": "the dataset is being built: ask again after Retry-After"}},
            summary="Training and validation targets of a dataset (for the threshold editor)")
async def get_targets(request: Request, state: StateDep, settings: DatasetDep) -> Response:

    def build() -> schemas.TargetsResponse:
        t = state.training_targets(settings)
        return schemas.TargetsResponse(dataset=settings_model(settings), train_mmh=floats(t["train_mmh"]),
                                       val_mmh=floats(t["val_mmh"]), set_points_mmh=floats(t["set_points_mmh"]))

    return await answer_when_built(request, state, ("targets", settings), "the dataset's windows", build,
                                   ready=state.problem_ready(settings), settings=settings)
