"""``/api/sessions/{id}/checks``: the session checks of a dataset setting (segments, the parts kept
after the ground-truth trim, windows per split, warnings such as an empty validation split);
see :mod:`rainfall_core.session_checks`. Read from the disdrometer log and the bag indexes (no
point is decoded); remembered per (session, window length) for the life of the service."""

from __future__ import annotations

import threading
from typing import Any

from fastapi import APIRouter

from app.server.deps import StateDep
from app.server.params import param_query
from app.state import InspectorState
from rainfall_core import settings as S

router = APIRouter(prefix="/api/sessions/{session_id}/checks", tags=["sessions"])

_lock = threading.Lock()
_memo: dict[tuple[int, str, float], dict[str, Any]] = {}


def session_checks(state: InspectorState, session_id: str, duration_s: float | None = None) -> dict[str, Any]:
    """The checks of ``session_id`` under its default settings (``duration_s`` overriding the
    window length) as a JSON-ready dict."""
    from rainfall_core.session_checks import check_session

    settings = state.default_settings(session_id)
    duration = float(settings.duration_s if duration_s is None else duration_s)
    key = (id(state), session_id, duration)
    with _lock:
        hit = _memo.get(key)
    if hit is None:
        hit = check_session(state.dataset_config(settings.with_overrides(duration_s=duration))).to_dict()
        with _lock:
            _memo[key] = hit
    return hit


@router.get("", summary="Session checks: segments, kept parts, windows per split, warnings")
def get_checks(session_id: str, state: StateDep,
               duration_s: float | None = param_query(S.DURATION_S)) -> dict[str, Any]:
    state.session(session_id)
    return session_checks(state, session_id, duration_s)
