"""Normalizer of the MST length: expected EMST length of N uniform random points in the crop box.

The paper defines the normalized MST length as the MST length of the frame's points divided by
the MST length of the same number of uniformly distributed points in the crop box: ~1 for a
uniform cloud, below 1 for a clustered one, above 1 for points pushed to the box's faces.

The expectation is tabulated by Monte Carlo once per crop box: point counts log-spaced from 2 to
``MAX_COUNT``, ``reps(n)`` clouds each, from a fixed seed, so every machine computes the same
table. Between counts the table is interpolated linearly in log(count)-log(length) (the EMST of
uniform points grows like n^(2/3), a straight line there); beyond the largest count it is
extrapolated along the last segment of that line. The table is stored as JSON in the user cache
folder (``$LIDAR_RAINFALL_CACHE``, else ``$XDG_CACHE_HOME/lidar-rainfall``, else
``~/.cache/lidar-rainfall``) and held in memory per process; it is never recomputed per frame.
"""

from __future__ import annotations

import json
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rainfall_core.cachefile import cache_root, json_checksum_ok, json_with_checksum
from rainfall_core.features.mst import emst_length
from rainfall_core.fileio import atomic_write_text
from rainfall_core.preprocess.crop import CropBox

TABLE_VERSION = 1
SEED = 20240406
MAX_COUNT = 8192
N_COUNTS = 32

_memory: dict[tuple, MstNormalizer] = {}
_lock = threading.Lock()


def table_counts() -> np.ndarray:
    """The tabulated point counts (int64, increasing, from 2 to MAX_COUNT)."""
    return np.unique(np.round(np.geomspace(2, MAX_COUNT, N_COUNTS)).astype(np.int64))


def reps_for(n: int) -> int:
    """Monte Carlo clouds per count: relative spread shrinks like 1/sqrt(n), so fewer are needed."""
    return int(min(64, max(4, math.ceil(6000 / n))))


@dataclass(frozen=True, eq=False)
class MstNormalizer:
    """Expected EMST length (m) of n uniform points in ``box``, tabulated.

    Attributes:
        box: the crop box.
        counts: (T,) tabulated point counts.
        mean_m: (T,) mean EMST length at each count (m).
        std_m: (T,) standard deviation of the EMST length (m), for reference.
    """

    box: CropBox
    counts: np.ndarray
    mean_m: np.ndarray
    std_m: np.ndarray

    @classmethod
    def for_box(cls, box: CropBox, *, cache_dir: str | os.PathLike[str] | None = None) -> MstNormalizer:
        """The table of ``box``: from memory, else from the disk cache, else computed and cached."""
        root = Path(cache_dir) if cache_dir is not None else cache_root()
        key = (box, str(root))
        with _lock:
            if key in _memory:
                return _memory[key]
        path = root / "mst-normalizer" / f"v{TABLE_VERSION}_{box.key}.json"
        table = _load(path, box)
        if table is None:
            table = compute_table(box)
            try:
                atomic_write_text(path, json_with_checksum(table.to_json()))
            except OSError:
                pass  # a read-only cache costs recomputation next time, not a failure
        with _lock:
            _memory[key] = table
        return table

    def to_json(self) -> dict:
        return {"version": TABLE_VERSION, "seed": SEED, "size_m": self.box.size_m, "z_min_m": self.box.z_min_m,
                "z_max_m": self.box.z_max_m, "counts": self.counts.tolist(), "mean_m": self.mean_m.tolist(),
                "std_m": self.std_m.tolist()}

    def expected_length_m(self, n: int | np.ndarray) -> float | np.ndarray:
        """Expected EMST length (m) of ``n`` uniform points; 0 for n < 2. Vectorized over ``n``."""
        arr = np.asarray(n, dtype=np.float64)
        out = np.zeros(arr.shape)
        ok = arr >= 2
        if np.any(ok):
            lx, ly = np.log(self.counts.astype(np.float64)), np.log(self.mean_m)
            x = np.log(arr[ok])
            y = np.interp(x, lx, ly)
            hi = x > lx[-1]
            if np.any(hi):  # extrapolate along the last segment
                slope = (ly[-1] - ly[-2]) / (lx[-1] - lx[-2])
                y[hi] = ly[-1] + slope * (x[hi] - lx[-1])
            out[ok] = np.exp(y)
        return float(out) if np.ndim(n) == 0 else out

    def normalize(self, length_m: float, n: int) -> float:
        """MST length divided by its uniform expectation; 0.0 when n < 2 (no tree)."""
        if n < 2:
            return 0.0
        return float(length_m) / float(self.expected_length_m(n))


def compute_table(box: CropBox, *, counts: np.ndarray | None = None, seed: int = SEED) -> MstNormalizer:
    """Monte Carlo table for ``box`` (about a second for the default counts)."""
    counts = table_counts() if counts is None else np.asarray(counts, dtype=np.int64)
    rng = np.random.default_rng([seed, TABLE_VERSION])
    lo, hi = box.lower, box.upper
    means, stds = [], []
    for n in counts:
        lengths = [emst_length(rng.uniform(lo, hi, (int(n), 3))) for _ in range(reps_for(int(n)))]
        means.append(float(np.mean(lengths)))
        stds.append(float(np.std(lengths)))
    return MstNormalizer(box=box, counts=counts, mean_m=np.array(means), std_m=np.array(stds))


def _load(path: Path, box: CropBox) -> MstNormalizer | None:
    """The cached table, or None if absent, unreadable, or for another box/version."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        if not json_checksum_ok(raw):  # damaged (or written before checksums): computed again
            return None
        if (raw.get("version") != TABLE_VERSION or raw.get("seed") != SEED or raw.get("size_m") != box.size_m
                or raw.get("z_min_m") != box.z_min_m or raw.get("z_max_m") != box.z_max_m):
            return None
        counts = np.asarray(raw["counts"], dtype=np.int64)
        mean = np.asarray(raw["mean_m"], dtype=np.float64)
        std = np.asarray(raw["std_m"], dtype=np.float64)
        if (counts.ndim != 1 or len(counts) < 2 or mean.shape != counts.shape or std.shape != counts.shape
                or np.any(np.diff(counts) <= 0) or not np.all(np.isfinite(mean)) or np.any(mean <= 0)):
            return None
        return MstNormalizer(box=box, counts=counts, mean_m=mean, std_m=std)
    except (OSError, ValueError, KeyError, TypeError):
        return None
