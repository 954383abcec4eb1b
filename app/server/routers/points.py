"""``/api/models/{id}/points``: target, prediction, error probability and split of every window.

When the model's dataset is not in memory (evicted from the bounded cache, or an imported model)
it is built in the background (202 while it runs)."""

from __future__ import annotations

from typing import Literal, cast

from fastapi import APIRouter, Request, Response

from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import floats
from app.server.deps import ModelDep, StateDep

router = APIRouter(prefix="/api/models/{model_id}/points", tags=["evaluation"])


@router.get("", response_model=schemas.PointsResponse,
            responses={202: {"description": "the model's dataset is being built: ask again after Retry-After"}},
            summary="Evaluation points (the Fig. 1 scatter)")
async def get_points(request: Request, entry: ModelDep, state: StateDep) -> Response:

    def build() -> schemas.PointsResponse:
        p = state.evaluation_points(entry.id)
        problem = state.problem(entry.settings)  # in memory: the points were computed from it
        recording = None
        if problem.source_train is not None and problem.source_val is not None:
            recording = [str(s) for s in list(problem.source_train) + list(problem.source_val)]
        return schemas.PointsResponse(model_id=entry.id, target_mmh=floats(p.target_mmh),
                                      prediction_mmh=floats(p.prediction_mmh), error_prob=floats(p.error_prob),
                                      split=cast("list[Literal['train', 'val']]", [str(s) for s in p.split]),
                                      t_s=None if p.t_s is None else floats(p.t_s),
                                      recording=recording)

    return await answer_when_built(request, state, ("points", entry.id), "the model's evaluation points", build,
                                   ready=state.evaluation_points_ready(entry.id), settings=entry.settings)
