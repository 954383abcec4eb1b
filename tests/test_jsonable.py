"""rainfall_core.jsonable: the one converter to plain JSON (model files, results, API responses)."""

from __future__ import annotations

import dataclasses
import json
import math
from collections import namedtuple

import numpy as np

from rainfall_core.jsonable import finite, finite_list, jsonable


def test_jsonable_gives_plain_json_values_with_null_for_non_finite_numbers() -> None:
    @dataclasses.dataclass
    class Row:
        n: int
        score: float

    Pair = namedtuple("Pair", "a b")
    value = {1: np.float32(0.5), "nan": float("nan"), "arr": np.array([[1.0, np.inf], [2.0, 3.0]]),
             "flag": np.bool_(True), "count": np.int64(7), "row": Row(2, float("-inf")), "pair": Pair(1, "x"),
             "names": np.array(["a", "b"]), "tuple": (np.nan, 1)}
    out = jsonable(value)
    assert out == {"1": 0.5, "nan": None, "arr": [[1.0, None], [2.0, 3.0]], "flag": True, "count": 7,
                   "row": {"n": 2, "score": None}, "pair": {"a": 1, "b": "x"}, "names": ["a", "b"],
                   "tuple": [None, 1]}
    assert type(out["flag"]) is bool and type(out["count"]) is int
    json.dumps(out, allow_nan=False)  # strict JSON
    assert finite(math.inf) is None and finite(np.float64(2.0)) == 2.0
    assert finite_list([[1.234, math.nan]], digits=1) == [1.2, None]
