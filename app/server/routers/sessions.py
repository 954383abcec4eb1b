"""``/api/sessions``: the configured session folders."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter

from app.server import schemas
from app.server.convert import gate_info, settings_model
from app.server.deps import StateDep
from app.state import ForbiddenPathError, InspectorState
from rainfall_core.model.modelfile import MODEL_EXTENSION

router = APIRouter(prefix="/api/sessions", tags=["sessions"])
#: Model files: ours (.rfm), and .npz names users gave with --out (the header says what a file is).
MODEL_SUFFIXES = (MODEL_EXTENSION, ".npz")


def session_info(state: InspectorState, sid: str) -> schemas.SessionInfo:
    s = state.session(sid)

    def seg(x) -> schemas.SegmentInfo:
        return schemas.SegmentInfo(recording=x.recording, name=x.name, start_s=x.start_s, end_s=x.end_s,
                                   nominal_rate_mmh=x.nominal_rate_mmh)

    recordings = []
    for r in s.recordings:
        segs = s.segments_of(r.name)
        recordings.append(schemas.RecordingInfo(
            name=r.name, platform=r.platform, start_s=min((g.start_s for g in segs), default=None),
            end_s=max((g.end_s for g in segs), default=None)))
    root = s.root
    # Model files live beside session.toml (``model.rfm``) or in ``models/``; bags are never listed.
    found = [p for p in root.glob("model*") if p.suffix in MODEL_SUFFIXES]
    found += [p for p in (root / "models").glob("*") if p.suffix in MODEL_SUFFIXES]
    model_files = sorted(p.relative_to(root).as_posix() for p in found
                         if p.is_file() and _inside(state, sid, p, root))
    defaults = state.default_settings(sid)
    return schemas.SessionInfo(
        id=sid, name=s.name, sensor=s.sensor, frame_rate_hz=s.frame_rate_hz, recordings=recordings,
        segments=[seg(x) for x in s.segments], validation=[seg(x) for x in s.validation],
        feature_defaults=settings_model(defaults), model_files=model_files,
        point_gate=gate_info(state.dataset_config(defaults).gate))


@router.get("", response_model=list[schemas.SessionInfo], summary="List the configured sessions")
def list_sessions(state: StateDep) -> list[schemas.SessionInfo]:
    return [session_info(state, sid) for sid in state.session_ids]


@router.get("/{session_id}", response_model=schemas.SessionInfo, summary="One session: recordings, segments")
def get_session(session_id: str, state: StateDep) -> schemas.SessionInfo:
    return session_info(state, session_id)


def _inside(state: InspectorState, sid: str, path: Path, root: Path) -> bool:
    """Whether ``path`` (a model file found in the session folder) stays inside it once its
    symbolic links are followed: the list offers only files an import accepts."""
    try:
        state.resolve_in_session(sid, path.relative_to(root).as_posix())
    except ForbiddenPathError:
        return False
    return True
