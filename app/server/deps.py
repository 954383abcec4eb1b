"""Dependencies injected into the routers: the shared :class:`app.state.InspectorState`, the
dataset every dataset endpoint reads from its query (:data:`DatasetDep`: the fields of
:class:`app.server.schemas.DatasetFields`, bounds from :mod:`rainfall_core.settings`), the
model a ``/api/models/{model_id}/...`` route acts on and the ``split`` query."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request

from app.server.params import param_query
from app.server.schemas import DatasetFields, NoiseMode, Split
from app.state import DatasetSettings, InspectorState, ModelEntry
from rainfall_core import settings as S
from rainfall_core.errors import ConfigError, DataError


def get_state(request: Request) -> InspectorState:
    """The process-wide inspector state the app was created with."""
    return request.app.state.inspector


StateDep = Annotated[InspectorState, Depends(get_state)]


def _gate_query(exclude_boxes: str | None, intensity_min: float | None, intensity_max: float | None) -> dict:
    """Parse and check the gate query (``exclude_boxes`` is JSON: ``[[x0,y0,z0,x1,y1,z1], ...]``,
    ``[]`` for none); a DataError (422) names the parameter and the rule of rainfall_core.settings."""
    import json

    boxes = None
    try:
        if exclude_boxes is not None:
            try:
                parsed = json.loads(exclude_boxes)
            except (ValueError, RecursionError):  # deep nesting ([[[[...]]]]) exhausts the parser's recursion
                raise ConfigError(f"query parameter exclude_boxes: not JSON, or nested too deeply: "
                                  f"{exclude_boxes[:80]!r} (give [[x_min, y_min, z_min, x_max, y_max, z_max], "
                                  "...])") from None
            boxes = [list(b) for b in S.check_exclude_boxes(parsed, "query parameter exclude_boxes")]
        S.check_intensity_range(intensity_min, intensity_max, "query parameters intensity_min/intensity_max")
    except ConfigError as exc:
        raise DataError(str(exc)) from None
    return {"exclude_boxes": boxes, "intensity_min": intensity_min, "intensity_max": intensity_max}


_NOISE_QUERY = Query(None, description=S.NOISE.help)
_BOXES_QUERY = Query(None, max_length=4000, description="JSON list of exclusion boxes [[x_min, y_min, z_min, "
                                                        "x_max, y_max, z_max], ...] (m, sensor frame; [] for none)")


def dataset_query(crop_size_m: float | None = param_query(S.CROP_SIZE_M),
                  duration_s: float | None = param_query(S.DURATION_S),
                  noise: NoiseMode | None = _NOISE_QUERY,
                  exclude_boxes: str | None = _BOXES_QUERY, intensity_min: float | None = param_query(S.INTENSITY_MIN),
                  intensity_max: float | None = param_query(S.INTENSITY_MAX)) -> DatasetFields:
    """``?crop_size_m=&duration_s=&noise=&exclude_boxes=&intensity_min=&intensity_max=``: the
    :class:`app.server.schemas.DatasetFields` of a query (the boxes as one JSON parameter)."""
    return DatasetFields(crop_size_m=crop_size_m, duration_s=duration_s, noise=noise,
                         **_gate_query(exclude_boxes, intensity_min, intensity_max))


DatasetQueryDep = Annotated[DatasetFields, Depends(dataset_query)]


def requested_dataset(state: StateDep, fields: DatasetQueryDep, session_id: str | None = None) -> DatasetSettings:
    """The one dependency of every route that takes a dataset query (window features, targets,
    estimates, frames): the query's fields over the settings in force for ``session_id`` (the
    route's path parameter, or a query parameter; the first session when not given), checked
    once by the session's resolver (:meth:`app.datasets.Datasets.request_settings`)."""
    return state.request_settings(session_id, **fields.overrides())


DatasetDep = Annotated[DatasetSettings, Depends(requested_dataset)]


def model_entry(state: StateDep,
                model_id: str = Path(description="a model id, or `active` for the active model")) -> ModelEntry:
    """The model of a ``/api/models/{model_id}/...`` route (unknown id: 404; no model yet: 503)."""
    return state.model(None if model_id == "active" else model_id)


_SPLIT_QUERY = Query("val", description="which windows: the training or validation split, or all of them")


def split_query(split: Split = _SPLIT_QUERY) -> Split:
    """``?split=train|val|all`` of the evaluation endpoints (default val)."""
    return split


ModelDep = Annotated[ModelEntry, Depends(model_entry)]
SplitDep = Annotated[Split, Depends(split_query)]
