"""Dependencies injected into the routers: the shared :class:`app.state.InspectorState`."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from app.state import InspectorState


def get_state(request: Request) -> InspectorState:
    """The process-wide inspector state the app was created with."""
    return request.app.state.inspector


StateDep = Annotated[InspectorState, Depends(get_state)]
