"""The reference MST the exact fast EMST (``rainfall_core.features.mst``) is tested against.

Textbook Prim on the dense distance matrix: O(P^2) time and memory, so only for test-sized
clouds. It is an oracle, not production code: the feature path uses ``mst.emst_edges`` (whose
own dense kernel ``mst._prim`` computes distances on the fly). It lives with the tests.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist


def prim_dense_mst_length(points: np.ndarray) -> float:
    """Total MST length (m) of ``points`` (P, D) in m by Prim on the full distance matrix; 0 for P < 2."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n < 2:
        return 0.0
    d = cdist(p, p)
    in_tree = np.zeros(n, bool)
    key = np.full(n, np.inf)
    key[0] = 0.0
    total = 0.0
    for _ in range(n):
        u = int(np.argmin(np.where(in_tree, np.inf, key)))
        total += key[u]
        in_tree[u] = True
        np.minimum(key, d[u], out=key)
    return float(total)
