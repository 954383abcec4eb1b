"""``/api/cutoff``: the error-probability cutoff the page's filter, the 3D view and the live page
share (default and rule: :data:`rainfall_core.settings.CUTOFF`). An estimate at or above it is
shown as *uncertain* with the mixture's 5-95 % range instead of a number."""

from __future__ import annotations

from fastapi import APIRouter

from app.server import schemas
from app.server.deps import StateDep

router = APIRouter(prefix="/api/cutoff", tags=["service"])


@router.get("", response_model=schemas.CutoffResponse, summary="The shared error-probability cutoff")
def get_cutoff(state: StateDep) -> schemas.CutoffResponse:
    return schemas.CutoffResponse(cutoff=state.cutoff)


@router.put("", response_model=schemas.CutoffResponse, summary="Set the shared error-probability cutoff")
def put_cutoff(req: schemas.CutoffRequest, state: StateDep) -> schemas.CutoffResponse:
    return schemas.CutoffResponse(cutoff=state.set_cutoff(req.cutoff))
