"""The simulated-session cache shared by ``rainfall demo`` and ``rainfall experiment``.

A session simulated from a preset and a seed is kept in ``<cache root>/sessions/<key>``
(:func:`rainfall_core.cachefile.cache_root`: ``LIDAR_RAINFALL_CACHE`` moves it), the key naming
the preset, the seed and a hash of the preset's text and of :data:`SIMULATOR_VERSION`, so that
editing the preset, or a new simulator whose physics changed, simulates a new session (a user's
cache never hands out a session made by older physics). A session is simulated into a
temporary folder beside its target and renamed into place
with its completion marker, so an interrupted simulation never looks like a cached one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

from rainfall_core.cachefile import cache_root
from rainfall_core.fileio import atomic_directory, atomic_write_text

__all__ = ["COMPLETE_MARKER", "SESSIONS_DIR_NAME", "SIMULATOR_VERSION", "sessions_dir", "session_key", "is_complete",
           "simulated_session"]

#: The simulator's physics and output layout: bumped whenever a preset would simulate differently
#: (2: rain echoes from the link budget, integer reflectivity, centred stamps, truth table).
SIMULATOR_VERSION = 2
#: Written last into a cached session: the preset's SHA-256 and the seed; it means "complete".
COMPLETE_MARKER = ".simulation-complete"
#: The folder of the cache root that holds simulated sessions.
SESSIONS_DIR_NAME = "sessions"


def sessions_dir() -> Path:
    """``<cache root>/sessions``."""
    return cache_root() / SESSIONS_DIR_NAME


def _digest(preset_path: Path) -> str:
    h = hashlib.sha256(f"simulator {SIMULATOR_VERSION}\n".encode())
    h.update(preset_path.read_bytes())
    return h.hexdigest()


def session_key(preset_path: Path, seed: int | None) -> str:
    """Folder name of a simulated session: ``<preset stem>-seed<seed>-<12 hex of the hash of the
    simulator version and the preset's text>``
    (``seed`` None: the preset's own seed, named ``preset``)."""
    return f"{preset_path.stem}-seed{'preset' if seed is None else seed}-{_digest(preset_path)[:12]}"


def _marker_text(preset_path: Path, seed: int | None) -> str:
    return f"{_digest(preset_path)}\nseed {seed}\n"


def is_complete(folder: Path, preset_path: Path, seed: int | None) -> bool:
    """Whether ``folder`` holds a finished simulation of this preset text and seed."""
    marker = folder / COMPLETE_MARKER
    try:
        return marker.is_file() and marker.read_text(encoding="utf-8") == _marker_text(preset_path, seed)
    except (OSError, UnicodeDecodeError):
        return False


def simulated_session(preset_path: Path, seed: int | None = None, *, cache_dir: Path | None = None,
                      fresh: bool = False, progress: bool = False,
                      note: Callable[[str], None] | None = None) -> tuple[Path, bool]:
    """The cached session of ``preset_path`` and ``seed``, simulated now if missing, incomplete,
    stale (another preset text) or ``fresh``.

    Args:
        preset_path: the simulator preset (TOML).
        seed: overrides the preset's seed (None: the preset's).
        cache_dir: where sessions are kept (default :func:`sessions_dir`).
        progress: the simulator's progress bar.
        note: receives one line per step ("using the cached session ...", "simulating ...").
    Returns:
        (the session folder, whether it was reused from the cache).
    """
    from rainfall_core.simulation import load_preset, simulate_session

    target = (cache_dir if cache_dir is not None else sessions_dir()) / session_key(preset_path, seed)
    tell = note or (lambda _line: None)
    if not fresh and is_complete(target, preset_path, seed):
        tell(f"using the cached simulated session {target}")
        return target, True
    preset = load_preset(preset_path)
    tell(f"simulating {preset_path.name} into {target}")
    with atomic_directory(target, replace=True) as tmp:  # an incomplete or stale cached copy
        simulate_session(preset, tmp, seed=seed, progress=progress, note=note)
        atomic_write_text(tmp / COMPLETE_MARKER, _marker_text(preset_path, seed))
    return target, False
