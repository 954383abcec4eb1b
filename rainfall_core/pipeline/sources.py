"""Where a dataset's frames come from: the cloud topic it reads, and a file's identity.

The first stage of the pipeline: a recording's bag holds the raw cloud topic and, optionally, a
rain-noise topic already extracted; which one a dataset reads follows its noise mode. A bag's
identity (its files' paths, sizes and modification times) tells the caches of this package that
a bag is still the one they were built from.
"""

from __future__ import annotations

from pathlib import Path

from rainfall_core.io.session import Session
from rainfall_core.preprocess.noise import NoiseSettings


def source_topic(session: Session, noise: NoiseSettings) -> str:
    """The topic the frames are read from: the session's noise topic (if it has one) when the
    noise mode is ``none`` (the points are noise already), else the raw cloud topic."""
    if noise.mode == "none":
        return session.topics.noise or session.topics.cloud
    return session.topics.cloud


def file_identity(path: Path) -> list:
    """``[[resolved path, size (bytes), mtime (ns)], ...]`` of ``path`` (a file) or of every file
    under it (a bag folder), sorted: equal as long as no file was replaced or changed."""
    if path.is_file():
        files = [path]
    else:
        files = sorted(p for p in path.rglob("*") if p.is_file())
    out = []
    for f in files:
        st = f.stat()
        out.append([str(f.resolve()), st.st_size, st.st_mtime_ns])
    return out
