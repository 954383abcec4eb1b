"""What the page reads of the 3D views and how it moves them (``/api/view``), on the side of the
views: :func:`views_state` says where each view is, :func:`move_views` moves the views a click
on the page moves. The viewer calls them for the API in its own process
(:meth:`app.viewer.InspectorViewer.views_state` / ``move``) or, when the views are served from
their own process (:mod:`app.view_process`), for a message from the API process.

Shapes: plain JSON-ready dicts (they cross a process boundary as they are).
"""

from __future__ import annotations

from typing import Any

from rainfall_core.errors import RainfallError


class ViewUnavailableError(RainfallError):
    """The 3D views cannot answer: their process did not start, has stopped or did not answer in
    time (``/api/view`` answers 503 with this message)."""


def describe_view(view: Any) -> dict[str, Any]:
    """One view: client id, recording, time (unix s and from the recording's start), colouring,
    its dataset settings, whether the active model was trained with them (``match``:
    :meth:`app.model_match.MatchReport.as_dict`), the estimate of the window on screen
    (``estimate``: :meth:`app.estimate.Estimate.as_dict`) and what it is building."""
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


def views_state(viewer: Any) -> dict[str, Any]:
    """``GET /api/view``: the presenter, every open view and the primary one (described)."""
    views = [viewer.shared] if viewer.shared is not None else list(viewer.views.values())
    primary = viewer.primary
    return {"presenter_id": viewer.presenter_id, "views": [describe_view(v) for v in views if not v.stopped],
            "primary": None if primary is None else describe_view(primary)}


def move_views(viewer: Any, *, recording: str | None = None, t_s: float | None = None,
               colouring: dict[str, Any] | None = None) -> dict[str, Any]:
    """``POST /api/view`` (checked by the route): the views a click on the page moves
    (:meth:`app.viewer.InspectorViewer.page_targets`) show ``recording`` at ``t_s`` (unix s) with
    ``colouring``; with no such view open, the Foxglove playback (``viewer.foxglove``, ``serve
    --foxglove``) follows the cursor itself. Returns :func:`views_state`."""
    targets = viewer.page_targets()
    for view in targets:
        if recording is not None:
            view.set_recording(recording)
        if t_s is not None:
            view.seek(float(t_s))
        if colouring:
            view.set_colouring(**colouring)
    foxglove = getattr(viewer, "foxglove", None)
    if foxglove is not None and t_s is not None and not targets:
        foxglove.seek(recording, float(t_s))
    return views_state(viewer)
