"""The model file: one self-describing, versioned ``.npz`` (no pickle; loading runs no code).

Layout: a zip (numpy ``.npz``, read with ``allow_pickle=False``) holding

- ``header``: uint8 array, UTF-8 JSON: ``format`` ("lidar-rainfall-model"), ``version``,
  ``settings`` (depth, thresholds in level order, degree, max_iter, tol, prior, seed, support,
  window), ``feature_names``, per gate/expert node the scalars (range, sample counts, Gamma
  posterior parameters, iterations), ``training_metrics``, caller's ``extra``, the list of
  arrays with dtype and shape, and ``checksum``: SHA-256 over the canonical JSON of everything
  else in the header plus every array's name, dtype, shape and bytes;
- per node ``gate3.basis.x_mean``, ``gate3.model.mean``, ... float64 arrays.

A truncated zip, a flipped byte (zip CRC or checksum), an edited header (checksum), an
unknown version, and anything :func:`rainfall_core.arrayfile.read_npz` refuses (a bare ``.npy``,
forged sizes, object/structured dtypes) each fail with a :class:`ModelFileError` saying which.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core import __version__
from rainfall_core.arrayfile import read_npz
from rainfall_core.errors import ModelFileError
from rainfall_core.fileio import atomic_open
from rainfall_core.jsonable import jsonable
from rainfall_core.model.basis import PolynomialBasis
from rainfall_core.model.moe import ExpertNode, GateNode, MixtureOfExperts
from rainfall_core.model.vb_linear import VBLinearRegression
from rainfall_core.model.vb_logistic import VBLogisticRegression

FORMAT_NAME = "lidar-rainfall-model"
FORMAT_VERSION = 1
#: The extension of model files the project writes (any name loads: the header says what it is).
MODEL_EXTENSION = ".rfm"
_HEADER = "header"
_BASIS_FIELDS = ("x_mean", "x_std", "terms", "phi_mean", "phi_std")
_MODEL_FIELDS = ("mean", "cov", "cov_factor", "bounds")


def _checksum(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    body = {k: v for k, v in header.items() if k != "checksum"}
    h.update(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\0{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


def _range_json(r: tuple[float, float]) -> list[float | None]:
    return [r[0], None if math.isinf(r[1]) else r[1]]


def _range_from(r: list[Any]) -> tuple[float, float]:
    """A node range from its JSON (a bad value raises, and the loader names the file)."""
    return float(r[0]), math.inf if r[1] is None else float(r[1])


def save_model(model: MixtureOfExperts, path: str | os.PathLike[str], *, extra: dict[str, Any] | None = None) -> None:
    """Write a fitted model to ``path`` atomically.

    Args:
        model: a fitted :class:`MixtureOfExperts`.
        path: destination (conventionally ``*.npz``).
        extra: JSON-able metadata stored as is (e.g. the problem file and config it came from).
    """
    if not model.is_fitted:
        raise ModelFileError("cannot save an untrained model")
    arrays: dict[str, np.ndarray] = {}
    nodes: dict[str, list[dict[str, Any]]] = {"gates": [], "experts": []}
    for kind, items in (("gate", model.gates_), ("expert", model.experts_)):
        for node in items:
            prefix = f"{kind}{node.index}"
            entry: dict[str, Any] = {"index": node.index, "range": _range_json(node.range),
                                     "n_samples": node.n_samples, "reason": node.reason, "trained": node.trained}
            if isinstance(node, GateNode):
                entry.update(threshold=node.threshold, n_balanced=node.n_balanced)
            if node.trained:
                b, m = node.basis, node.model
                entry["basis_degree"] = b.degree  # type: ignore[union-attr]
                for f in _BASIS_FIELDS:
                    arrays[f"{prefix}.basis.{f}"] = np.asarray(getattr(b, f))
                for f in _MODEL_FIELDS:
                    arrays[f"{prefix}.model.{f}"] = np.asarray(getattr(m, f), dtype=np.float64)
                entry.update(a_n=m.a_n, b_n=m.b_n, n_iter=m.n_iter, converged=m.converged)  # type: ignore[union-attr]
                if isinstance(m, VBLinearRegression):
                    entry.update(c_n=m.c_n, d_n=m.d_n)
            nodes[f"{kind}s"].append(entry)
    header: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "written_by": f"lidar-rainfall {__version__}",
        "settings": model.settings(),
        "feature_names": list(model.feature_names_),
        "gates": nodes["gates"],
        "experts": nodes["experts"],
        "training_metrics": model.training_metrics_,
        "extra": extra or {},
        "arrays": {k: {"dtype": v.dtype.str, "shape": list(v.shape)} for k, v in sorted(arrays.items())},
    }
    header = jsonable(header)
    header["checksum"] = _checksum(header, arrays)
    blob = np.frombuffer(json.dumps(header, indent=1, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **{_HEADER: blob}, **arrays)  # type: ignore[arg-type]  # numpy stub: **kwds as a bool


def _read(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found")
    contents = read_npz(path, fail="truncated, corrupted or not a model file", error=ModelFileError)
    if _HEADER not in contents:
        raise ModelFileError(f"{path}: not a lidar-rainfall model file (no '{_HEADER}' entry)")
    odd = [k for k, v in contents.items() if k != _HEADER and v.dtype.kind not in "iuf"]
    if odd:
        raise ModelFileError(f"{path}: not a lidar-rainfall model file (entry '{odd[0]}' is "
                             f"{contents[odd[0]].dtype}, expected numbers)")
    blob = contents.pop(_HEADER)
    if blob.dtype != np.uint8 or blob.ndim != 1:
        raise ModelFileError(f"{path}: not a lidar-rainfall model file (the header is {blob.dtype} {blob.shape}, "
                             "expected UTF-8 bytes)")
    try:
        header = json.loads(bytes(blob).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ModelFileError(f"{path}: the model header is not valid JSON (tampered or corrupted): "
                             f"{str(exc)[:200] or type(exc).__name__}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        found = header.get('format') if isinstance(header, dict) else None
        raise ModelFileError(f"{path}: not a lidar-rainfall model file (format is {found!r})")
    version = header.get("version")
    if version != FORMAT_VERSION:
        raise ModelFileError(f"{path}: unsupported model file version {version!r} (this build reads version "
                             f"{FORMAT_VERSION})")
    try:
        checksum = _checksum(header, contents)
    except (ValueError, TypeError, RecursionError):  # NaN or odd values json.loads let through
        checksum = None
    if checksum is None or header.get("checksum") != checksum:
        raise ModelFileError(f"{path}: checksum mismatch: the model file was modified or corrupted")
    return header, contents


def read_model_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The verified JSON header of a model file (settings, feature names, metrics, extra)."""
    header, _ = _read(Path(path))
    return header


def load_model(path: str | os.PathLike[str]) -> MixtureOfExperts:
    """Read a model file written by :func:`save_model`; the loaded model predicts bit-identically."""
    path = Path(path)
    header, arrays = _read(path)
    try:
        s = header["settings"]
        model = MixtureOfExperts(
            s["depth"], s["thresholds"], degree=s["degree"], max_iter=s["max_iter"], tol=s["tol"],
            prior=s["prior"], seed=s["seed"], support=s["support"], window_rel=s["window_rel"],
            window_floor_mmh=s["window_floor_mmh"])
        gates = [_node(GateNode, e, arrays, "gate") for e in header["gates"]]
        experts = [_node(ExpertNode, e, arrays, "expert") for e in header["experts"]]
        if len(gates) != model.n_gates or len(experts) != model.n_experts:
            raise ValueError("node count does not match the depth")
        model._set_nodes(gates, experts, tuple(header["feature_names"]))  # type: ignore[arg-type]
        model.training_metrics_ = header.get("training_metrics", {})
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError) as exc:
        raise ModelFileError(f"{path}: malformed model file ({type(exc).__name__}: {exc})") from None
    return model


def _node(cls: type, e: dict[str, Any], arrays: dict[str, np.ndarray], kind: str) -> GateNode | ExpertNode:
    prefix = f"{kind}{e['index']}"
    kwargs: dict[str, Any] = {"index": int(e["index"]), "range": _range_from(e["range"]),
                              "n_samples": int(e["n_samples"]), "reason": e.get("reason", "")}
    if cls is GateNode:
        kwargs.update(threshold=float(e["threshold"]), n_balanced=int(e["n_balanced"]))
    node = cls(**kwargs)
    if e["trained"]:
        node.basis = PolynomialBasis(degree=int(e["basis_degree"]),
                                     **{f: arrays[f"{prefix}.basis.{f}"] for f in _BASIS_FIELDS})
        common: dict[str, Any] = {f: arrays[f"{prefix}.model.{f}"] for f in ("mean", "cov", "cov_factor")}
        common.update(a_n=float(e["a_n"]), b_n=float(e["b_n"]), n_iter=int(e["n_iter"]),
                      converged=bool(e["converged"]), bounds=arrays[f"{prefix}.model.bounds"].tolist())
        if cls is GateNode:
            node.model = VBLogisticRegression(**common)
        else:
            node.model = VBLinearRegression(c_n=float(e["c_n"]), d_n=float(e["d_n"]), **common)
    return node
