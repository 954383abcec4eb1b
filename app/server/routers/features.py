"""``/api/sessions/{id}/recordings/{name}/features``: the window features of a recording."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import floats, settings_model
from app.server.deps import DatasetDep, StateDep
from rainfall_core.jsonable import finite_list

router = APIRouter(prefix="/api/sessions/{session_id}/recordings/{recording}/features", tags=["features"])


@router.get("", response_model=schemas.WindowFeatures,
            responses={202: {"description": "the features are being built: ask again after Retry-After"}},
            summary="Window features of one recording (a new crop box is built in the background)")
async def get_features(request: Request, session_id: str, recording: str, state: StateDep,
                       settings: DatasetDep) -> Response:
    state.recording(session_id, recording)

    def build() -> schemas.WindowFeatures:
        from rainfall_core.features import window_feature_names
        from rainfall_core.pipeline import empty_features_warning

        tl = state.timeline(settings, recording, model_id=None)
        table = state.frame_table(settings, recording)
        names = list(window_feature_names(list(table.names)))
        empty = empty_features_warning(state.dataset_config(settings), {recording: table.n_points})
        return schemas.WindowFeatures(session_id=session_id, recording=recording, settings=settings_model(settings),
                                      feature_names=names, t_s=floats(tl.window_t_s),
                                      X=[floats(r) for r in tl.X], target_mmh=finite_list(tl.target_mmh),
                                      warnings=[empty] if empty else [])

    return await answer_when_built(request, state, ("features", settings, recording), "window features", build,
                                   ready=state.timeline_ready(settings, recording), settings=settings,
                                   recording=recording)
