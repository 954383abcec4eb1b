"""``/api/sessions/{id}/recordings/{name}/estimate``: the estimate of a recording at a time, as
the 3D view shows it, for any dataset setting and model.

The model's dataset record is compared with the settings first (:mod:`app.model_match`): when
they differ the answer is ``409`` with the note and both settings (``model_settings``,
``features_settings``, ``differences``, ``matching_models``), never a number. Otherwise the
timeline of those settings is built (``202`` while it builds, with its progress) and the newest
window complete at ``t_s`` is described: its kind (kept, trimmed, transition), the prediction
and error probability, whether it is *uncertain* at the shared cutoff, the mixture's 5-95 % range.
"""

from __future__ import annotations

from fastapi import APIRouter, Query, Request, Response

from app.estimate import window_estimate
from app.model_match import require_match
from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import settings_model
from app.server.deps import DatasetDep, StateDep
from app.state import UnknownIdError

router = APIRouter(prefix="/api/sessions/{session_id}/recordings/{recording}/estimate", tags=["features"])


@router.get("", response_model=schemas.EstimateResponse,
            responses={202: {"description": "the features are being built: ask again after Retry-After"},
                       409: {"description": "the model was trained on features made otherwise: the note and both "
                                            "settings, no number"}},
            summary="The estimate at a time (409 when the model was trained on other features)")
async def get_estimate(request: Request, session_id: str, recording: str, state: StateDep, settings: DatasetDep,
                       t_s: float = Query(..., description="time (unix s); the newest window complete then"),
                       model_id: str | None = Query(None, description="a model id (default: the active model)")
                       ) -> Response:
    state.recording(session_id, recording)
    entry = state.model(model_id)
    require_match(state, settings, entry.id, shown="the request asks for")

    def build() -> schemas.EstimateResponse:
        tl = state.timeline(settings, recording, model_id=entry.id)
        w = tl.window_at(t_s)
        if w is None:
            raise UnknownIdError(f"recording '{recording}' has no complete window at t_s = {t_s}")
        est = window_estimate(tl, w, state.cutoff)
        d = est.as_dict()
        return schemas.EstimateResponse(model_id=entry.id, session_id=session_id, recording=recording,
                                        settings=settings_model(settings), t_s=t_s,
                                        **{k: d[k] for k in schemas.EstimateResponse.model_fields
                                           if k in d and k not in ("model_id",)})

    return await answer_when_built(request, state, ("estimate", settings, recording, entry.id, t_s), "window features",
                                   build, ready=state.timeline_ready(settings, recording, entry.id), settings=settings,
                                   recording=recording)
