"""``/api/sessions/{id}/recordings/{name}/frames``: the noise points of each frame."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from app.server import schemas
from app.server.builds import answer_when_built
from app.server.convert import floats, settings_model
from app.server.deps import DatasetDep, StateDep
from app.server.limits import MAX_FRAME_LIST, MAX_FRAME_POINTS
from app.state import UnknownIdError
from rainfall_core.errors import DataError

router = APIRouter(prefix="/api/sessions/{session_id}/recordings/{recording}/frames", tags=["frames"])


@router.get("", response_model=schemas.FrameList,
            responses={202: {"description": "the frames are being extracted: ask again after Retry-After"}},
            summary=f"Frame times and noise point counts (at most {MAX_FRAME_LIST} frames per request)")
async def list_frames(request: Request, session_id: str, recording: str, state: StateDep, settings: DatasetDep,
                      start: int = Query(0, ge=0, description="index of the first frame to list"),
                      stop: int | None = Query(None, ge=0, description="one past the last frame to list "
                                                                       "(default: the end of the recording)"),
                      ) -> Response:
    state.recording(session_id, recording)
    if stop is not None and stop < start:
        raise DataError(f"stop = {stop} is before start = {start}")
    if stop is not None and stop - start > MAX_FRAME_LIST:
        raise DataError(f"stop - start = {stop - start} frames; a frame list has at most max_frame_list = "
                        f"{MAX_FRAME_LIST} frames per request")

    def build() -> schemas.FrameList:
        frames = state.noise_frames(settings, recording)
        first = min(start, len(frames))
        end = len(frames) if stop is None else min(stop, len(frames))
        if end - first > MAX_FRAME_LIST:
            raise DataError(f"recording '{recording}' has {len(frames)} frames; a frame list has at most "
                            f"max_frame_list = {MAX_FRAME_LIST} frames per request: page with start and stop")
        page = frames[first:end]
        return schemas.FrameList(session_id=session_id, recording=recording, settings=settings_model(settings),
                                 count=len(frames), start=first, stop=max(end, first),
                                 t_s=[float(f.t_s) for f in page], n_points=[int(len(f.points)) for f in page])

    return await answer_when_built(request, state, ("frames", settings, recording, start, stop), "noise frames",
                                   build, ready=state.noise_frames_ready(settings, recording), settings=settings,
                                   recording=recording)


@router.get("/{index}", response_model=schemas.FramePoints,
            responses={202: {"description": "the frames are being extracted: ask again after Retry-After"}},
            summary="Points of one frame")
async def get_frame(request: Request, session_id: str, recording: str, index: int, state: StateDep,
                    settings: DatasetDep,
                    kind: schemas.FrameKind = "noise",
                    decimate: int = Query(1, ge=1, le=1000, description="keep every n-th point"),
                    max_points: int = Query(min(200_000, MAX_FRAME_POINTS), ge=1, le=MAX_FRAME_POINTS,
                                            description=f"cap after decimation (at most {MAX_FRAME_POINTS})"),
                    ) -> Response:
    state.recording(session_id, recording)
    return await answer_when_built(
        request, state, ("frame", settings, recording, index, kind, decimate, max_points), "noise frames",
        lambda: frame_points(state, settings, session_id, recording, index, kind, decimate, max_points),
        ready=state.noise_frames_ready(settings, recording), settings=settings, recording=recording)


def frame_points(state, settings, session_id: str, recording: str, index: int, kind: schemas.FrameKind, decimate: int,
                 max_points: int) -> schemas.FramePoints:
    """The (decimated) points of frame ``index``: its noise points or the raw cloud logged with it."""
    frames = state.noise_frames(settings, recording)
    if not 0 <= index < len(frames):
        raise UnknownIdError(f"recording '{recording}' has frames 0..{len(frames) - 1}, not {index}")
    t_s = float(frames[index].t_s)
    points = frames[index].points if kind == "noise" else state.raw_frame(session_id, recording,
                                                                            int(frames[index].bag_time_ns))
    n = int(len(points))
    step = max(decimate, int(np.ceil(n / max_points)) if n > max_points else 1)
    sel = points[::step]
    names = sel.dtype.names or ()
    intensity = sel["intensity"] if "intensity" in names else np.zeros(len(sel))
    return schemas.FramePoints(session_id=session_id, recording=recording, index=index, t_s=t_s, kind=kind,
                               n_points=n, x_m=floats(sel["x"]), y_m=floats(sel["y"]), z_m=floats(sel["z"]),
                               intensity=floats(intensity))
