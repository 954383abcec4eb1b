"""Does a model fit the features it is applied to? The one rule every estimate passes first.

A model learned the relation between window features and rain rate *for one way of making the
features*: crop box, z range, window duration and step, noise extraction, point gate (exclusion
boxes, intensity range) and the per-frame features. Applied to features made another way (a
15 m box when it saw 10 m boxes) it still returns numbers, confident and wrong. So every place
that shows an estimate (the inspector page, the 3D view, the live page, the API) compares the
model's *dataset record* with the record of the features at hand, and on any difference shows
no number but the difference in words (:func:`mismatch_note`).

A record is a plain JSON-able dict (what model files store as ``extra["dataset"]``)::

    {"crop_size_m": 10.0, "z_min_m": -1.0, "z_max_m": 4.0, "duration_s": 10.0, "step_s": 1.0,
     "noise": "none", "exclude_boxes": [[x0, y0, z0, x1, y1, z1], ...], "intensity_min": None,
     "intensity_max": None, "features": ["mean_count", "std_count", ...]}

:func:`dataset_record` makes the complete record of a pipeline config. A record may lack keys
(model files written before a key was recorded, an API client that says only its crop box):
:func:`complete_record` fills them from a base record (the session's settings, or the defaults of
:mod:`rainfall_core.settings`), and :func:`differences` compares only the keys both records have.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rainfall_core import settings as S

__all__ = ["RECORD_KEYS", "Difference", "dataset_record", "default_record", "complete_record", "differences",
           "mismatch_note", "record_of_model_extra"]

#: The keys of a dataset record, in the order differences are listed.
RECORD_KEYS = ("crop_size_m", "z_min_m", "z_max_m", "duration_s", "step_s", "noise", "exclude_boxes",
               "intensity_min", "intensity_max", "features")
#: Numbers closer than this compare equal (records go through JSON and float formatting).
_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Difference:
    """One setting in which the model's dataset and the features differ.

    ``key``: the record key; ``what``: the setting in words (``crop box``); ``model`` and
    ``features``: each side's value in words (``a 10 m box``, ``15 m``)."""

    key: str
    what: str
    model: str
    features: str

    def as_dict(self) -> dict[str, str]:
        return {"key": self.key, "what": self.what, "model": self.model, "features": self.features}


def dataset_record(cfg: Any, feature_names: Sequence[str] | None = None) -> dict[str, Any]:
    """The complete record of the features a :class:`rainfall_core.dataset.DatasetConfig` makes.

    ``feature_names``: the window feature names (default ``cfg.feature_names``)."""
    gate = cfg.gate
    lo, hi = gate.intensity_range if gate.intensity_range is not None else (None, None)
    return {"crop_size_m": float(cfg.box.size_m), "z_min_m": float(cfg.box.z_min_m),
            "z_max_m": float(cfg.box.z_max_m), "duration_s": float(cfg.duration_s), "step_s": float(cfg.step_s),
            "noise": str(cfg.noise.mode), "exclude_boxes": [b.as_list() for b in gate.exclusions],
            "intensity_min": None if lo is None else float(lo), "intensity_max": None if hi is None else float(hi),
            "features": [str(n) for n in (cfg.feature_names if feature_names is None else feature_names)]}


def default_record() -> dict[str, Any]:
    """The record of the defaults of :mod:`rainfall_core.settings` (no gate, the default features)."""
    from rainfall_core.features.windows import window_feature_names

    return {"crop_size_m": S.CROP_SIZE_M.default, "z_min_m": S.Z_MIN_M.default, "z_max_m": S.Z_MAX_M.default,
            "duration_s": S.DURATION_S.default, "step_s": S.STEP_S.default, "noise": S.NOISE.default,
            "exclude_boxes": [], "intensity_min": None, "intensity_max": None,
            "features": list(window_feature_names(S.FRAME_FEATURES))}


def complete_record(partial: Mapping[str, Any] | None, base: Mapping[str, Any]) -> dict[str, Any]:
    """``partial``'s keys of :data:`RECORD_KEYS` over ``base`` (the keys it does not state).

    An intensity bound stated alone keeps the other side's bound of ``base`` (as the manifest's
    gate merges key by key)."""
    out = {k: base.get(k) for k in RECORD_KEYS if k in base}
    for k in RECORD_KEYS:
        # exclude_boxes None: "the session's boxes" (DatasetSettings), not a value of its own
        if partial is not None and k in partial and not (k == "exclude_boxes" and partial[k] is None):
            out[k] = partial[k]
    return out


def record_of_model_extra(extra: Mapping[str, Any] | None, base: Mapping[str, Any],
                          feature_names: Sequence[str] | None = None) -> dict[str, Any]:
    """The record of a model file: its ``extra["dataset"]`` over ``base``, with the model's own
    window feature names (the model file always knows those)."""
    ds = extra.get("dataset") if isinstance(extra, Mapping) else None
    record = complete_record(ds if isinstance(ds, Mapping) else None, base)
    if feature_names:
        record["features"] = [str(n) for n in feature_names]
    return record


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=_TOLERANCE)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return bool(a == b)


def _num(v: Any) -> str:
    return f"{float(v):g}"


def _boxes(v: Any) -> str:
    if not v:
        return "no exclusion box"
    return f"{len(v)} exclusion box{'es' if len(v) > 1 else ''} " + " ".join(
        "[" + ", ".join(_num(x) for x in b) + "]" for b in v)


def _features(v: Any) -> str:
    names = [str(n) for n in v or ()]
    frame = [n[len("mean_"):] for n in names if n.startswith("mean_")]
    return "features " + ", ".join(frame if frame and len(frame) * 2 == len(names) else names)


#: Per key: (the setting in words, the model side's wording, the features side's wording).
_WORDS: dict[str, tuple[str, Any, Any]] = {
    "crop_size_m": ("crop box", lambda v: f"a {_num(v)} m box", lambda v: f"{_num(v)} m"),
    "duration_s": ("window duration", lambda v: f"{_num(v)} s windows", lambda v: f"{_num(v)} s"),
    "step_s": ("window step", lambda v: f"windows every {_num(v)} s", lambda v: f"every {_num(v)} s"),
    "noise": ("noise extraction", lambda v: f"noise extraction '{v}'", lambda v: f"'{v}'"),
    "exclude_boxes": ("exclusion boxes", _boxes, _boxes),
    "features": ("features", _features, _features),
}


def differences(model_record: Mapping[str, Any], features_record: Mapping[str, Any]) -> tuple[Difference, ...]:
    """The settings in which ``model_record`` and ``features_record`` differ, in words, in the
    order of :data:`RECORD_KEYS` (only keys both records state are compared; the z range and the
    intensity range are one difference each)."""
    out: list[Difference] = []
    for key in RECORD_KEYS:
        if key in ("z_min_m", "intensity_min"):
            name, unit = ("z", "m") if key == "z_min_m" else ("intensity", "")
            out.extend(_range_difference(model_record, features_record, name, key, key.replace("_min", "_max"), unit))
            continue
        if key in ("z_max_m", "intensity_max") or key not in model_record or key not in features_record:
            continue
        a, b = model_record[key], features_record[key]
        if not _same(a, b):
            what, on_model, on_features = _WORDS[key]
            out.append(Difference(key, what, on_model(a), on_features(b)))
    return tuple(out)


def _range_difference(model_record: Mapping[str, Any], features_record: Mapping[str, Any], name: str,
                      lo_key: str, hi_key: str, unit: str) -> list[Difference]:
    """The difference of a (lo, hi) pair of keys, as one (none if equal or not stated by both)."""
    keys = [k for k in (lo_key, hi_key) if k in model_record and k in features_record]
    if not keys or all(_same(model_record[k], features_record[k]) for k in keys):
        return []
    suffix = f" {unit}" if unit else ""

    def words(record: Mapping[str, Any]) -> str:
        lo, hi = record.get(lo_key), record.get(hi_key)
        if name == "intensity" and lo is None and hi is None:
            return "every intensity"
        return f"{name} {'-inf' if lo is None else _num(lo)}..{'inf' if hi is None else _num(hi)}{suffix}"

    return [Difference(f"{name}_range", f"{name} range", words(model_record), words(features_record))]


def mismatch_note(model_name: str, diffs: Sequence[Difference], *, shown: str = "the view shows") -> str:
    """``model m1 was trained with a 10 m box; the view shows 15 m`` (every difference, joined)."""
    if not diffs:
        return ""
    trained = ", ".join(d.model for d in diffs)
    seen = ", ".join(d.features for d in diffs)
    return f"model {model_name} was trained with {trained}; {shown} {seen}"
