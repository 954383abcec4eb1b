"""``/api/models/{id}/filter``: the uncertainty filter (drop predictions above an error probability).

Both endpoints need the model's evaluation points; when its dataset is not in memory (evicted from
the bounded cache, or an imported model) they are built in the background (202 while it runs)."""

from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import floats
from app.server.deps import ModelDep, SplitDep, StateDep
from app.server.limits import MAX_CURVE_POINTS
from app.server.params import param_query
from rainfall_core.evaluation import rmse
from rainfall_core.jsonable import finite, finite_list
from rainfall_core.settings import CUTOFF

router = APIRouter(prefix="/api/models/{model_id}/filter", tags=["filter"])

BUILDING: dict[int | str, dict[str, Any]] = {
    202: {"description": "the model's dataset is being built: ask again after Retry-After"}}


@router.get("", response_model=schemas.FilterResponse, responses=BUILDING,
            summary="RMSE and retention at one cutoff")
async def filter_at(request: Request, entry: ModelDep, state: StateDep, split: SplitDep,
                    cutoff: float = param_query(CUTOFF, CUTOFF.default)) -> Response:

    def build() -> schemas.FilterResponse:
        r = state.filter_at(cutoff, split=split, model_id=entry.id)
        y, pred, _ = state.evaluation_points(entry.id).select(split)
        rmse_kept = float(r.rmse)
        return schemas.FilterResponse(model_id=entry.id, split=split, cutoff=cutoff,
                                      rmse_mmh=finite(rmse_kept),
                                      rmse_all_mmh=rmse(y, pred),
                                      retention=float(r.retention), n_kept=int(r.n_kept), n=int(r.n))

    return await answer_when_built(request, state, ("filter", entry.id, cutoff, split),
                                   "the model's evaluation points", build,
                                   ready=state.evaluation_points_ready(entry.id), settings=entry.settings)


@router.get("/curve", response_model=schemas.CurveResponse, responses=BUILDING,
            summary="RMSE and retention over all cutoffs")
async def filter_curve(request: Request, entry: ModelDep, state: StateDep, split: SplitDep,
                       max_points: int = Query(MAX_CURVE_POINTS, ge=2, le=MAX_CURVE_POINTS,
                                               description=f"thin the curve evenly to this many cutoffs "
                                                           f"(at most {MAX_CURVE_POINTS})")) -> Response:

    def build() -> schemas.CurveResponse:
        c = state.filter_curve(split=split, model_id=entry.id)
        keep = thin_indices(len(c.cutoffs), max_points)
        return schemas.CurveResponse(model_id=entry.id, split=split, cutoffs=floats(c.cutoffs[keep]),
                                     rmse_mmh=finite_list(c.rmse[keep]), retention=floats(c.retention[keep]))

    return await answer_when_built(request, state, ("filter-curve", entry.id, split, max_points),
                                   "the model's evaluation points", build,
                                   ready=state.evaluation_points_ready(entry.id), settings=entry.settings)


def thin_indices(n: int, max_points: int) -> np.ndarray:
    """(<= max_points,) evenly spread indices into ``n`` points, the first and the last included."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))
