"""``/api/view``: the page and the 3D view share one time cursor.

``GET /api/view`` says where the 3D view is (recording, time, colouring of the primary view,
and every connected viewer's position), with what it shows: its dataset settings, whether the
active model was trained with them (``match``: :meth:`app.model_match.MatchReport.as_dict`), the
estimate of the window on screen (``estimate``: :meth:`app.estimate.Estimate.as_dict`) and what
it is building (``building``: text and fraction); ``POST /api/view`` moves it: a click on a window in the
page's scatter, filter curve or trace seeks the views *linked to the page* (each viewer has a
*Linked to the page* box, on by default), or the presenter's view when there is one (the others
follow it). 404 when the service runs without a 3D view, 503 when its views' process is not
answering (stopped, or too busy for :data:`app.view_process.CALL_TIMEOUT_S`).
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
    """The views the service serves: an :class:`app.viewer.InspectorViewer` in this process or
    the :class:`app.view_process.ViewProcess` serving them from their own (both answer
    ``views_state()`` and ``move(...)``: :mod:`app.viewer.page_link`)."""
    viewer = getattr(request.app.state, "viewer", None)
    if viewer is None:
        raise UnknownIdError("this service runs without a 3D view")
    return viewer


@router.get("", summary="Where the 3D view is: recording, time, colouring of each viewer")
def get_view(request: Request) -> dict[str, Any]:
    return _viewer(request).views_state()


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
    return viewer.move(recording=req.recording, t_s=req.t_s, colouring=colouring)
