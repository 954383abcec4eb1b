"""``/api/crop-sweep``: retrain at several crop-box sizes, rain points per frame and RMSE of each
(:mod:`app.crop_sweep`). ``POST`` answers 202 with the job; ``GET /api/crop-sweep/{id}`` its
progress and the rows finished so far."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, status
from pydantic import BaseModel, Field

from app.crop_sweep import MAX_SIZES, CropSweeps
from app.server.schemas import GateFields

router = APIRouter(prefix="/api/crop-sweep", tags=["models"])


class CropSweepRequest(GateFields, BaseModel):
    session_id: str | None = None
    sizes_m: list[float] | None = Field(None, max_length=MAX_SIZES,
                                        description="crop-box sides to try, m (default 6, 8, 10, 12, 15, 20)")


def sweeps(request: Request) -> CropSweeps:
    app_state = request.app.state
    if getattr(app_state, "crop_sweeps", None) is None:
        app_state.crop_sweeps = CropSweeps(app_state.inspector)
    return app_state.crop_sweeps


@router.post("", status_code=status.HTTP_202_ACCEPTED, summary="Start a crop sweep (returns the job)")
def start(req: CropSweepRequest, request: Request) -> dict[str, Any]:
    return sweeps(request).submit(req.session_id, req.sizes_m, gate=req.gate()).to_dict()


@router.get("", summary="Every crop sweep of this run")
def list_jobs(request: Request) -> list[dict[str, Any]]:
    return [j.to_dict() for j in sweeps(request).jobs()]


@router.get("/{job_id}", summary="A crop sweep's progress and rows")
def get_job(job_id: str, request: Request) -> dict[str, Any]:
    return sweeps(request).job(job_id).to_dict()
