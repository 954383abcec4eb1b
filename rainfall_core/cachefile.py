"""Verified cache entries: a checksum written with every entry, checked on every read.

A cache entry that is truncated (a full disk, a killed writer on a file system without atomic
rename), bit-flipped, or not a cache file at all is treated as missing: removed, so that the
caller computes it again and stores a good one. Nothing a user has to delete by hand, and never
a wrong value taken from a damaged entry.

Array entries are uncompressed ``.npz`` files holding the arrays plus ``_sha256``, the SHA-256 of
every array's name, dtype, shape and bytes. JSON entries carry a ``"sha256"`` member over the
canonical text of the rest (:func:`json_with_checksum`, :func:`json_checksum_ok`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.fileio import atomic_open

CHECKSUM_KEY = "_sha256"
#: Moves every cache of the project (frame tables, MST tables, simulated sessions, the demo's).
CACHE_ENV = "LIDAR_RAINFALL_CACHE"


def cache_root() -> Path:
    """The project's one cache folder: ``$LIDAR_RAINFALL_CACHE``, else
    ``$XDG_CACHE_HOME/lidar-rainfall``, else ``~/.cache/lidar-rainfall`` (created on first write)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lidar-rainfall"


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex) of ``arrays``: names, dtypes, shapes and contents, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def store_arrays(path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray | np.generic]) -> bool:
    """Write ``arrays`` and their checksum to ``path`` atomically. False (nothing written) if the
    cache folder cannot be written: a read-only cache only costs time."""
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload[CHECKSUM_KEY] = np.array(arrays_digest(payload))
    try:
        with atomic_open(path, "wb") as h:
            np.savez(h, **payload)  # type: ignore[arg-type]  # numpy's stub types **kwds as its bool flag
    except OSError:
        return False
    return True


def load_arrays(path: str | os.PathLike[str], keys: Sequence[str]) -> dict[str, np.ndarray] | None:
    """The arrays ``keys`` of the entry at ``path`` if it is there and intact, else None.

    A damaged entry (unreadable, a key missing, checksum mismatch) is removed.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            stored = {k: z[k] for k in z.files}
        checksum = str(stored.pop(CHECKSUM_KEY))
        if checksum != arrays_digest(stored) or any(k not in stored for k in keys):
            raise ValueError("checksum mismatch")
    except Exception:  # noqa: BLE001 - whatever the damage (zip, zlib, header, size): not a usable entry
        discard(path)
        return None
    return {k: stored[k] for k in keys}


def discard(path: str | os.PathLike[str]) -> None:
    """Remove a damaged cache entry (quietly: another process may have replaced or removed it)."""
    with contextlib.suppress(OSError):
        os.unlink(path)


def json_with_checksum(obj: Mapping[str, Any]) -> str:
    """``obj`` as JSON text with a ``"sha256"`` member over the canonical text of the rest."""
    body = {k: v for k, v in obj.items() if k != "sha256"}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()
    return json.dumps({**body, "sha256": digest})


def json_checksum_ok(raw: Any) -> bool:
    """Whether ``raw`` (a parsed JSON entry) carries a ``"sha256"`` that matches the rest."""
    if not isinstance(raw, dict) or not isinstance(raw.get("sha256"), str):
        return False
    body = {k: v for k, v in raw.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest() == raw["sha256"]
