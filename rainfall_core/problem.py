"""The regression problem file: windowed feature vectors and rain-rate targets.

This is the contract between the feature pipeline (which writes it), the model (which trains on
it) and everything that evaluates. Two formats:

- ``.npz`` with ``X_train`` (N, F), ``y_train`` (N,), ``X_val`` (M, F), ``y_val`` (M,),
  ``feature_names`` (F,), optional ``t_train``/``t_val`` (window centre, s) and
  ``source_train``/``source_val`` (name of the recording each window came from) and
  ``group_train``/``group_val`` (id of the constant-rate segment each window came from, e.g.
  ``run-a:2``; windows of one segment overlap and share their rain, so model selection holds out
  whole groups, see :mod:`rainfall_core.model.selection`).
  optional ``truth_train``/``truth_val`` (mm/h: the true rain rate in the lidar's volume, the mean
  over each window's frames like ``y``; simulated sessions) and ``target_noise_train``/
  ``target_noise_val`` (mm/h: the estimated standard deviation of each window's target from the
  disdrometer's drop counting, when its log carries particle counts);
  optional ``metadata`` (uint8, UTF-8 JSON object: e.g. ``{"partial": ...}``, the messages a
  ``rainfall features --allow-partial`` build could not read). Read by
  :func:`rainfall_core.arrayfile.read_npz`: sizes checked before allocating, numbers where
  numbers belong (strings for the names), no pickle.
- ``.csv`` with one column per feature, ``rain_rate`` (mm/h) and an optional ``split`` column
  (``train``/``val``; rows without it are training rows). Optional ``t``, ``source``, ``group``,
  ``truth`` and ``target_noise`` columns.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.arrayfile import read_npz
from rainfall_core.errors import DataError
from rainfall_core.fileio import atomic_open

_SPLITS = ("train", "val")
#: Optional per-window columns besides X and y: times, the true rate and the target's noise
#: (floats) and the string labels.
_EXTRAS = ("t", "source", "group", "truth", "target_noise")
_NUMERIC_EXTRAS = ("t", "truth", "target_noise")
#: Optional per-window rates (mm/h): finite and >= 0.
_RATE_EXTRAS = ("truth", "target_noise")
#: Bound on the JSON metadata of a problem file (bytes).
MAX_METADATA_BYTES = 1024 * 1024


@dataclass(frozen=True)
class RegressionProblem:
    """Feature vectors and targets for the training and validation splits.

    Attributes:
        X_train: (N, F) float64 features.
        y_train: (N,) float64 rain rate, mm/h, >= 0.
        X_val: (M, F) float64 features (M may be 0).
        y_val: (M,) float64 rain rate, mm/h.
        feature_names: F names, in column order.
        t_train, t_val: window centre times (s) or None.
        source_train, source_val: recording name of each window or None.
        group_train, group_val: segment id (str) of each window or None (hand-made problems).
        truth_train, truth_val: true rain rate (mm/h) per window or None (only a simulator knows it).
        target_noise_train, target_noise_val: estimated standard deviation (mm/h) of each window's
            target from the disdrometer's drop counting, or None.
        metadata: JSON-able facts about how the file was made (``{"partial": ...}`` when
            messages of a damaged bag were skipped); only the ``.npz`` format stores it.
    """

    X_train: np.ndarray
    y_train: np.ndarray
    X_val: np.ndarray
    y_val: np.ndarray
    feature_names: tuple[str, ...]
    t_train: np.ndarray | None = None
    t_val: np.ndarray | None = None
    source_train: np.ndarray | None = None
    source_val: np.ndarray | None = None
    group_train: np.ndarray | None = None
    group_val: np.ndarray | None = None
    truth_train: np.ndarray | None = None
    truth_val: np.ndarray | None = None
    target_noise_train: np.ndarray | None = None
    target_noise_val: np.ndarray | None = None
    origin: str = field(default="<memory>", compare=False)
    metadata: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        validate_problem(self)

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    def split(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(X, y) of ``"train"`` or ``"val"``."""
        if name == "train":
            return self.X_train, self.y_train
        if name == "val":
            return self.X_val, self.y_val
        raise ValueError(f"unknown split {name!r}")


def validate_problem(p: RegressionProblem) -> None:
    """Check shapes, finiteness and target signs; raise :class:`DataError` naming the problem."""
    where = p.origin
    names = p.feature_names
    if len(names) == 0:
        raise DataError(f"{where}: no feature columns")
    if len(set(names)) != len(names):
        raise DataError(f"{where}: duplicate feature names {list(names)}")
    for split in _SPLITS:
        X = getattr(p, f"X_{split}")
        y = getattr(p, f"y_{split}")
        if X.ndim != 2 or X.shape[1] != len(names):
            raise DataError(f"{where}: X_{split} has shape {X.shape}, expected (N, {len(names)})")
        if y.ndim != 1 or y.shape[0] != X.shape[0]:
            raise DataError(f"{where}: y_{split} has shape {y.shape}, expected ({X.shape[0]},)")
        if not np.all(np.isfinite(X)):
            row, col = np.argwhere(~np.isfinite(X))[0]
            raise DataError(f"{where}: X_{split} has a non-finite value (row {row}, feature '{names[col]}')")
        if not np.all(np.isfinite(y)):
            raise DataError(f"{where}: y_{split} has a non-finite value (row {int(np.argmax(~np.isfinite(y)))})")
        if np.any(y < 0):
            raise DataError(f"{where}: y_{split} has a negative rain rate (row {int(np.argmax(y < 0))}: {y[y < 0][0]})")
        for extra in _EXTRAS:
            arr = getattr(p, f"{extra}_{split}")
            if arr is not None and arr.shape != y.shape:
                raise DataError(f"{where}: {extra}_{split} has shape {arr.shape}, expected {y.shape}")
            if arr is not None and extra in _RATE_EXTRAS and not (np.all(np.isfinite(arr)) and np.all(arr >= 0)):
                raise DataError(f"{where}: {extra}_{split} must be finite and >= 0 mm/h")
    for extra in _EXTRAS:
        if (getattr(p, f"{extra}_train") is None) != (getattr(p, f"{extra}_val") is None):
            if extra in _RATE_EXTRAS:
                raise DataError(f"{where}: {extra}_train and {extra}_val must be given together")
    if p.X_train.shape[0] == 0:
        raise DataError(f"{where}: the training split is empty")


def make_problem(X_train, y_train, X_val, y_val, feature_names, *, t_train=None, t_val=None,
                 source_train=None, source_val=None, group_train=None, group_val=None,
                 truth_train=None, truth_val=None, target_noise_train=None, target_noise_val=None,
                 origin: str = "<memory>", metadata: dict[str, Any] | None = None) -> RegressionProblem:
    """Build a validated problem from array-likes (copied to float64 / str arrays)."""
    def f64(a, name):
        try:
            return np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(f"{origin}: {name} is not numeric") from None

    def opt(a, kind):
        if a is None:
            return None
        if kind == "t":
            try:
                return np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError):
                raise DataError(f"{origin}: an optional per-window column is not numeric") from None
        return np.asarray(a).astype(str)

    X_val_arr = f64(X_val, "X_val")
    if X_val_arr.size == 0:
        X_val_arr = X_val_arr.reshape(0, len(feature_names))
    return RegressionProblem(
        X_train=f64(X_train, "X_train"), y_train=f64(y_train, "y_train"),
        X_val=X_val_arr, y_val=f64(y_val, "y_val").reshape(-1),
        feature_names=tuple(str(n) for n in feature_names),
        t_train=opt(t_train, "t"), t_val=opt(t_val, "t"),
        source_train=opt(source_train, "s"), source_val=opt(source_val, "s"),
        group_train=opt(group_train, "s"), group_val=opt(group_val, "s"),
        truth_train=opt(truth_train, "t"), truth_val=opt(truth_val, "t"),
        target_noise_train=opt(target_noise_train, "t"), target_noise_val=opt(target_noise_val, "t"),
        origin=origin, metadata=dict(metadata or {}),
    )


def save_problem(problem: RegressionProblem, path: str | os.PathLike[str]) -> None:
    """Write ``problem`` as ``.npz`` (atomically). ``.csv`` paths are written as CSV."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        _save_csv(problem, path)
        return
    arrays: dict[str, np.ndarray] = {
        "X_train": problem.X_train, "y_train": problem.y_train,
        "X_val": problem.X_val, "y_val": problem.y_val,
        "feature_names": np.asarray(problem.feature_names, dtype=str),
    }
    for split in _SPLITS:
        for extra in _EXTRAS:
            arr = getattr(problem, f"{extra}_{split}")
            if arr is not None:
                arrays[f"{extra}_{split}"] = arr if extra in _NUMERIC_EXTRAS else np.asarray(arr, dtype=str)
    if problem.metadata:
        arrays["metadata"] = np.frombuffer(json.dumps(problem.metadata, sort_keys=True).encode(), dtype=np.uint8)
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as its bool flag


def load_problem(path: str | os.PathLike[str]) -> RegressionProblem:
    """Read a problem from ``.npz`` or ``.csv``; malformed files raise :class:`DataError`."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: problem file not found")
    if path.suffix.lower() == ".csv":
        return _load_csv(path)
    arrays = read_npz(path, fail="not a readable .npz problem file")
    missing = [k for k in ("X_train", "y_train", "X_val", "y_val", "feature_names") if k not in arrays]
    if missing:
        raise DataError(f"{path}: missing array(s) {', '.join(missing)}")
    for key, arr in arrays.items():
        _check_entry(path, key, arr)
    return make_problem(
        arrays["X_train"], arrays["y_train"], arrays["X_val"], arrays["y_val"], arrays["feature_names"],
        t_train=arrays.get("t_train"), t_val=arrays.get("t_val"),
        source_train=arrays.get("source_train"), source_val=arrays.get("source_val"),
        group_train=arrays.get("group_train"), group_val=arrays.get("group_val"),
        truth_train=arrays.get("truth_train"), truth_val=arrays.get("truth_val"),
        target_noise_train=arrays.get("target_noise_train"), target_noise_val=arrays.get("target_noise_val"),
        origin=str(path), metadata=_metadata(path, arrays.get("metadata")),
    )


#: What each entry of a problem file must be: dtype kinds and number of dimensions.
_NUMERIC, _TEXT = "iuf", "U"
_ENTRY_RULES: dict[str, tuple[str, int]] = {
    "X_train": (_NUMERIC, 2), "X_val": (_NUMERIC, 2), "y_train": (_NUMERIC, 1), "y_val": (_NUMERIC, 1),
    "t_train": (_NUMERIC, 1), "t_val": (_NUMERIC, 1), "feature_names": (_TEXT, 1),
    "source_train": (_TEXT, 1), "source_val": (_TEXT, 1), "group_train": (_TEXT, 1), "group_val": (_TEXT, 1),
    "truth_train": (_NUMERIC, 1), "truth_val": (_NUMERIC, 1),
    "target_noise_train": (_NUMERIC, 1), "target_noise_val": (_NUMERIC, 1),
    "metadata": ("u", 1),
}


def _check_entry(path: Path, key: str, arr: np.ndarray) -> None:
    """Numbers where numbers belong, strings for the names, the right number of dimensions."""
    rule = _ENTRY_RULES.get(key)
    if rule is None:
        return  # other entries are ignored (forward compatibility)
    kinds, ndim = rule
    if arr.dtype.kind not in kinds:
        want = "numbers" if kinds == _NUMERIC else "strings" if kinds == _TEXT else "bytes (uint8)"
        raise DataError(f"{path}: {key} has dtype {arr.dtype}, expected {want}")
    if key == "metadata" and arr.dtype != np.uint8:
        raise DataError(f"{path}: metadata has dtype {arr.dtype}, expected uint8 (UTF-8 JSON)")
    # an empty validation split may come as (0,) instead of (0, F); make_problem reshapes it
    if arr.ndim != ndim and not (key == "X_val" and arr.size == 0):
        raise DataError(f"{path}: {key} has {arr.ndim} dimension(s) (shape {arr.shape}), expected {ndim}")


def _metadata(path: Path, blob: np.ndarray | None) -> dict[str, Any]:
    if blob is None:
        return {}
    if blob.size > MAX_METADATA_BYTES:
        raise DataError(f"{path}: metadata is {blob.size} bytes (at most {MAX_METADATA_BYTES})")
    try:
        value = json.loads(blob.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DataError(f"{path}: metadata is not UTF-8 JSON ({type(exc).__name__})") from None
    if not isinstance(value, dict):
        raise DataError(f"{path}: metadata is not a JSON object")
    return value


def _csv_records(reader: Any, path: Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, fields) of each record; a malformed one (a field over the csv module's 128 KiB,
    a NUL byte) is a DataError naming the line."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise DataError(f"{path}:{reader.line_num}: malformed CSV ({exc})") from None
        yield reader.line_num, row


def _load_csv(path: Path) -> RegressionProblem:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a UTF-8 text file") from None
    records = _csv_records(csv.reader(io.StringIO(text)), path)
    try:
        header = [h.strip() for h in next(records)[1]]
    except StopIteration:
        raise DataError(f"{path}: empty CSV file") from None
    if "rain_rate" not in header:
        raise DataError(f"{path}: no 'rain_rate' column (columns: {', '.join(header)})")
    special = {"rain_rate", "split", "t", "source", "group", "truth", "target_noise"}
    feature_cols = [i for i, h in enumerate(header) if h not in special]
    if not feature_cols:
        raise DataError(f"{path}: no feature columns besides {', '.join(sorted(special & set(header)))}")
    idx = {h: i for i, h in enumerate(header)}
    rows: dict[str, dict[str, list]] = {s: {"X": [], "y": [], "t": [], "source": [], "group": [], "truth": [],
                                            "target_noise": []} for s in _SPLITS}
    for line_no, row in records:
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DataError(f"{path}:{line_no}: {len(row)} fields, header has {len(header)}")
        split = row[idx["split"]].strip().lower() if "split" in idx else "train"
        if split == "":
            split = "train"
        if split not in _SPLITS:
            raise DataError(f"{path}:{line_no}: split must be 'train' or 'val', got '{row[idx['split']]}'")
        try:
            feats = [float(row[i]) for i in feature_cols]
            y = float(row[idx["rain_rate"]])
            t = float(row[idx["t"]]) if "t" in idx else math.nan
            rates = {k: float(row[idx[k]]) if k in idx else 0.0 for k in _RATE_EXTRAS}
        except ValueError:
            raise DataError(f"{path}:{line_no}: non-numeric value") from None
        for k, v in rates.items():
            if not (math.isfinite(v) and v >= 0):
                raise DataError(f"{path}:{line_no}: column '{k}' must be finite and >= 0 mm/h, got {v}")
        if not all(math.isfinite(v) for v in feats) or not math.isfinite(y):
            raise DataError(f"{path}:{line_no}: non-finite value")
        if y < 0:
            raise DataError(f"{path}:{line_no}: negative rain rate {y}")
        bucket = rows[split]
        bucket["X"].append(feats)
        bucket["y"].append(y)
        bucket["t"].append(t)
        bucket["source"].append(row[idx["source"]] if "source" in idx else "")
        bucket["group"].append(row[idx["group"]].strip() if "group" in idx else "")
        for k, v in rates.items():
            bucket[k].append(v)
    names = [header[i] for i in feature_cols]
    F = len(names)

    def arr(split):
        b = rows[split]
        return np.asarray(b["X"], dtype=np.float64).reshape(-1, F), np.asarray(b["y"], dtype=np.float64)

    (Xt, yt), (Xv, yv) = arr("train"), arr("val")
    has_t, has_s, has_g = "t" in idx, "source" in idx, "group" in idx
    return make_problem(
        Xt, yt, Xv, yv, names,
        t_train=rows["train"]["t"] if has_t else None, t_val=rows["val"]["t"] if has_t else None,
        source_train=rows["train"]["source"] if has_s else None,
        source_val=rows["val"]["source"] if has_s else None,
        group_train=rows["train"]["group"] if has_g else None,
        group_val=rows["val"]["group"] if has_g else None,
        truth_train=rows["train"]["truth"] if "truth" in idx else None,
        truth_val=rows["val"]["truth"] if "truth" in idx else None,
        target_noise_train=rows["train"]["target_noise"] if "target_noise" in idx else None,
        target_noise_val=rows["val"]["target_noise"] if "target_noise" in idx else None,
        origin=str(path),
    )


def _save_csv(problem: RegressionProblem, path: Path) -> None:
    has_t = problem.t_train is not None
    has_s = problem.source_train is not None
    has_g = problem.group_train is not None
    rate_cols = [k for k in _RATE_EXTRAS if getattr(problem, f"{k}_train") is not None]
    header = (list(problem.feature_names) + ["rain_rate", "split"] + (["t"] if has_t else [])
              + (["source"] if has_s else []) + (["group"] if has_g else []) + rate_cols)
    with atomic_open(path, "w") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for split in _SPLITS:
            X, y = problem.split(split)
            t = getattr(problem, f"t_{split}")
            s = getattr(problem, f"source_{split}")
            g = getattr(problem, f"group_{split}")
            for i in range(len(y)):
                row = [repr(float(v)) for v in X[i]] + [repr(float(y[i])), split]
                if has_t:
                    row.append(repr(float(t[i])) if t is not None else "")
                if has_s:
                    row.append(str(s[i]) if s is not None else "")
                if has_g:
                    row.append(str(g[i]) if g is not None else "")
                for k in rate_cols:
                    row.append(repr(float(getattr(problem, f"{k}_{split}")[i])))
                writer.writerow(row)
