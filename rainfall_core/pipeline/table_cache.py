"""The pipeline's disk cache: frame tables (per-frame features) and background occupancy models.

An entry is ``<user cache>/<kind>/<recording>-<hash>.npz`` (``kind`` ``frames`` or
``background``; checksummed: a damaged entry is removed and rebuilt, :mod:`rainfall_core.cachefile`).
The hash covers the bag's identity (path, file sizes and modification times), the topic, the crop
box, the noise settings (and map file and pose topic for ``map``, the platform for
``background``), the point gate when one is active, the feature names, the MST normalizer version
and, for a table of the kept frames only, the kept ranges. The sampling duration and step are not
in it: changing them never recomputes frame features.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.cachefile import cache_root, discard, load_arrays, store_arrays
from rainfall_core.dataset import DatasetConfig
from rainfall_core.features.normalizer import SEED as MST_SEED
from rainfall_core.features.normalizer import TABLE_VERSION as MST_VERSION
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.sources import file_identity, source_topic

#: Raised when the layout of a cached entry changes (every older entry is then missed).
CACHE_VERSION = 1


def cache_key(session: Session, rec: Recording, cfg: DatasetConfig,
              keep: Sequence[tuple[float, float]] | None = None) -> str:
    """20 hex digits naming the features of ``rec`` under ``cfg`` (see the module docstring);
    ``keep``: a table of only the frames in these closed time ranges (unix s)."""
    noise = cfg.noise
    ident: dict[str, Any] = {
        "version": CACHE_VERSION, "bag": file_identity(rec.bag), "topic": source_topic(session, noise),
        "box": [cfg.box.size_m, cfg.box.z_min_m, cfg.box.z_max_m], "noise": noise.key,
        "features": list(cfg.frame_features), "mst": [MST_VERSION, MST_SEED],
    }
    if cfg.gate.active:  # only then: the tables of ungated settings keep their keys
        ident["gate"] = cfg.gate.key
    if noise.mode == "map":
        ident["map"] = file_identity(session.map_file) if session.map_file else None
        ident["poses"] = session.topics.odometry
    if noise.mode == "background":
        ident["platform"] = rec.platform
    if keep is not None:  # a table of only the frames in these ranges
        ident["kept"] = [[repr(float(a)), repr(float(b))] for a, b in keep]
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:20]


def cache_path(session: Session, rec: Recording, cfg: DatasetConfig, kind: str = "frames",
               keep: Sequence[tuple[float, float]] | None = None) -> Path:
    """The cache file of ``rec``'s ``kind`` entry (``frames`` or ``background``) under ``cfg``
    (in ``cfg.cache_dir``, else the user cache folder)."""
    root = cfg.cache_dir if cfg.cache_dir is not None else cache_root()
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in rec.name)
    return root / kind / f"{safe}-{cache_key(session, rec, cfg, keep)}.npz"


def load_table(path: Path, n_features: int) -> dict[str, np.ndarray] | None:
    """A frame-table entry ``{"t_s" (F,), "values" (F, n_features), "n_points" (F,)}``, or None
    (missing, or damaged or of another shape: then removed, see cachefile)."""
    out = load_arrays(path, ("t_s", "values", "n_points"))
    if out is None:
        return None
    F = len(out["t_s"])
    if out["t_s"].ndim != 1 or out["values"].shape != (F, n_features) or out["n_points"].shape != (F,):
        discard(path)
        return None
    return out


def store_table(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Store a frame table at ``path``, unless messages of its bag were skipped (``"lost"``)."""
    if "lost" in arrays:  # a table with messages missing must not serve a later (strict) run
        return
    store_arrays(path, arrays)  # with its checksum; a read-only cache only costs time
