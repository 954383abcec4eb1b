"""``/api/view``: the page and the 3D view share one time cursor.

``GET /api/view`` says where the 3D view is (recording, time, colouring of the primary view,
and every connected viewer's position), with what it shows: its dataset settings, whether the
active model was trained with them (``match``: :meth:`app.model_match.MatchReport.as_dict`), the
estimate of the window on screen (``estimate``: :meth:`app.estimate.Estimate.as_dict`) and what
it is building (``building``: text and fraction); ``POST /api/view`` moves it: a click on a window in the
page's scatter, filter curve or trace seeks the views *linked to the page* (each viewer has a
*Linked to the page* box, on by default), or the presenter's view when there is one (the others
follow it). 404 when the service runs without a 3D view.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from app.server.deps import StateDep
from app.state import UnknownIdError
from app.viewer.colouring import COLOUR_MAPS, FIELDS, MAX_ACCUMULATE, RANGE_MODES

router = APIRouter(prefix="/api/view", tags=["view"])


class ColouringRequest(BaseModel):
    field: str | None = Field(None, description=f"one of {', '.join(FIELDS)}")
    colour_map: str | None = Field(None, description=f"one of {', '.join(COLOUR_MAPS)}")
    range_mode: str | None = Field(None, description=f"one of {', '.join(RANGE_MODES)}")
    lo: float | None = None
    hi: float | None = None
    accumulate: int | None = Field(None, ge=1, le=MAX_ACCUMULATE)


class SeekRequest(BaseModel):
    t_s: float | None = Field(None, description="time to show (unix s, as the evaluation points' t_s)")
    recording: str | None = Field(None, description="recording to show (default: the one on screen)")
    colouring: ColouringRequest | None = None


def _viewer(request: Request):
    viewer = getattr(request.app.state, "viewer", None)
    if viewer is None:
        raise UnknownIdError("this service runs without a 3D view")
    return viewer


def _describe(view) -> dict[str, Any]:
    from app.model_match import check

    recording, settings, _index = view.position()
    t = view.current_time_s()
    c = view.colouring
    state = view.state
    match = check(state, settings).as_dict() if state.active_model_id is not None else None
    estimate = view.current_estimate()
    return {"client_id": view.client_id, "recording": recording, "t_s": t,
            "t_rel_s": None if t is None else round(t - view._t0, 3), "linked": view.linked_to_page,
            "presenter": view.client_id is not None and view.client_id == view.viewer.presenter_id,
            "colouring": {"field": c.field, "colour_map": c.colour_map, "range_mode": c.range_mode, "lo": c.lo,
                          "hi": c.hi, "accumulate": c.accumulate},
            "settings": {"crop_size_m": settings.crop_size_m, "duration_s": settings.duration_s,
                         "noise": settings.noise, **settings.gate_overrides()},
            "match": match, "estimate": None if estimate is None else estimate.as_dict(),
            "building": view.build_status()}


def _state_of(viewer) -> dict[str, Any]:
    views = [viewer.shared] if viewer.shared is not None else list(viewer.views.values())
    primary = viewer.primary
    return {"presenter_id": viewer.presenter_id, "views": [_describe(v) for v in views if not v.stopped],
            "primary": None if primary is None else _describe(primary)}


@router.get("", summary="Where the 3D view is: recording, time, colouring of each viewer")
def get_view(request: Request) -> dict[str, Any]:
    return _state_of(_viewer(request))


@router.post("", summary="Move the 3D view (the views linked to the page, or the presenter's) to a time")
def seek_view(req: SeekRequest, request: Request, state: StateDep) -> dict[str, Any]:
    viewer = _viewer(request)
    if req.recording is not None:
        state.recording(viewer.session_id, req.recording)  # 404 naming the recordings
    colouring = (None if req.colouring is None
                 else {k: v for k, v in req.colouring.model_dump().items() if v is not None})
    if colouring:
        from app.viewer.colouring import Colouring

        try:
            Colouring(**colouring)
        except (ValueError, TypeError) as exc:
            from rainfall_core.errors import DataError

            raise DataError(f"colouring: {exc}") from None
    targets = viewer.page_targets()
    for view in targets:
        if req.recording is not None:
            view.set_recording(req.recording)
        if req.t_s is not None:
            view.seek(float(req.t_s))
        if colouring:
            view.set_colouring(**colouring)
    # serve --foxglove: the primary view's frames drive it; with no 3D view open, the cursor itself
    foxglove = getattr(request.app.state, "foxglove", None)
    if foxglove is not None and req.t_s is not None and not targets:
        foxglove.seek(req.recording, float(req.t_s))
    return _state_of(viewer)
