"""``/api/models/{id}/points``: target, prediction, error probability and split of every window."""

from __future__ import annotations

from fastapi import APIRouter

from app.server import schemas
from app.server.convert import floats
from app.server.deps import StateDep
from app.server.routers.models import resolve_model_id

router = APIRouter(prefix="/api/models/{model_id}/points", tags=["evaluation"])


@router.get("", response_model=schemas.PointsResponse, summary="Evaluation points (the Fig. 1 scatter)")
def get_points(model_id: str, state: StateDep) -> schemas.PointsResponse:
    entry = state.model(resolve_model_id(state, model_id))
    p = state.evaluation_points(entry.id)
    return schemas.PointsResponse(model_id=entry.id, target_mmh=floats(p.target_mmh),
                                  prediction_mmh=floats(p.prediction_mmh), error_prob=floats(p.error_prob),
                                  split=[str(s) for s in p.split], t_s=None if p.t_s is None else floats(p.t_s))
