"""Dependencies injected into the routers: the shared :class:`app.state.InspectorState` and the
dataset query every dataset endpoint shares (bounds from :mod:`rainfall_core.settings`)."""

from __future__ import annotations

from typing import Annotated

from dataclasses import dataclass

from fastapi import Depends, Query, Request

from app.server.schemas import NoiseMode
from app.state import InspectorState
from rainfall_core import settings as S


def get_state(request: Request) -> InspectorState:
    """The process-wide inspector state the app was created with."""
    return request.app.state.inspector


StateDep = Annotated[InspectorState, Depends(get_state)]


@dataclass(frozen=True)
class DatasetQuery:
    """The dataset overrides of a request (None: the session's current setting)."""

    crop_size_m: float | None = None
    duration_s: float | None = None
    noise: str | None = None


def dataset_query(crop_size_m: float | None = Query(None, description=S.CROP_SIZE_M.help,
                                                    **S.CROP_SIZE_M.field_bounds()),
                  duration_s: float | None = Query(None, description=S.DURATION_S.help, **S.DURATION_S.field_bounds()),
                  noise: NoiseMode | None = Query(None, description=S.NOISE.help)) -> DatasetQuery:
    """``?crop_size_m=&duration_s=&noise=`` of the window endpoints (features, targets)."""
    return DatasetQuery(crop_size_m, duration_s, noise)


def frames_query(crop_size_m: float | None = Query(None, description=S.CROP_SIZE_M.help,
                                                   **S.CROP_SIZE_M.field_bounds()),
                 noise: NoiseMode | None = Query(None, description=S.NOISE.help)) -> DatasetQuery:
    """``?crop_size_m=&noise=`` of the frame endpoints (frames do not depend on the duration)."""
    return DatasetQuery(crop_size_m, None, noise)


DatasetQueryDep = Annotated[DatasetQuery, Depends(dataset_query)]
FramesQueryDep = Annotated[DatasetQuery, Depends(frames_query)]
