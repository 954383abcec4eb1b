"""Plain JSON values from the library's results: the one converter of model files, experiment
results, evaluation reports and API responses.

JSON has no NaN or infinity: a non-finite number becomes ``None`` (``null``) everywhere, so a
missing score reads the same in a results file, a model header and an API response.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np


def finite(value: Any) -> float | None:
    """``value`` as a float, or None when it is NaN or infinite."""
    v = float(value)
    return v if math.isfinite(v) else None


def finite_list(values: Any, digits: int | None = None) -> list[float | None]:
    """The numbers of ``values`` (any shape, flattened) as floats, non-finite ones None, rounded
    to ``digits`` decimals when given."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if digits is not None:
        arr = np.round(arr, digits)
    return [float(v) if math.isfinite(v) else None for v in arr.tolist()]


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON types: numpy scalars and arrays, dataclasses, named tuples, dicts (keys
    as text) and sequences converted recursively; non-finite floats None; anything else a number
    if it converts to one, else its text."""
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return finite(obj)
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "biufU":
            return jsonable(obj.tolist())
        return [str(v) for v in obj.reshape(-1)]
    if hasattr(obj, "_asdict"):
        return jsonable(obj._asdict())
    if hasattr(obj, "__dataclass_fields__"):
        return jsonable({k: getattr(obj, k) for k in obj.__dataclass_fields__})
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    with contextlib.suppress(TypeError, ValueError):
        return finite(obj)
    return str(obj)
