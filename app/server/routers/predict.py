"""``/api/predict``: the full posterior of one or many feature vectors."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Response

from app.model_match import require_match
from app.server import schemas
from app.server.convert import floats
from app.server.deps import StateDep
from app.state import pdf_grid
from rainfall_core.errors import DataError

router = APIRouter(prefix="/api/predict", tags=["predict"])


@router.post("", response_model=schemas.PredictResponse,
             responses={409: {"description": "`dataset` differs from the model's training features: the note and "
                                             "both settings, no number"}},
             summary="Gate probabilities, expert Gaussians, pdf, prediction and error probability")
def predict(req: schemas.PredictRequest, state: StateDep) -> Response:
    entry = state.model(req.model_id)
    if req.dataset is not None:  # the client says how its features were made: the model must fit them
        require_match(state, None, entry.id, shown="the features were made with", features=req.dataset.record())
    names = [str(n) for n in (getattr(entry.model, "feature_names_", None) or [])]
    X = np.asarray(req.features, dtype=float)
    if names and X.shape[1] != len(names):
        raise DataError(f"features: model '{entry.id}' takes {len(names)} features "
                        f"({', '.join(names)}), got vectors of length {X.shape[1]}")
    post = entry.model.posterior(X)
    grid = pdf = None
    if req.grid_points:
        g = pdf_grid(entry.model, req.grid_points)
        grid, pdf = floats(g), np.asarray(post.pdf(g), dtype=float).tolist()
    # Built from arrays this code made (no need to validate them again), written by pydantic-core.
    body = schemas.PredictResponse.model_construct(
        model_id=entry.id, feature_names=names, thresholds_mmh=floats(entry.thresholds),
        **{k: v.tolist() for k, v in post.record().items()}, grid_mmh=grid, pdf=pdf)
    return Response(content=body.model_dump_json(), media_type="application/json")
