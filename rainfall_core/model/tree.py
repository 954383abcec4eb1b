"""The gating tree's layout: thresholds in level order, node ranges, routing of probabilities.

Gates are numbered in level order (breadth first): gate k has children 2k+1 and 2k+2; for depth
D there are K = 2^D - 1 gates and M = 2^D experts, expert m being the m-th leaf from the left.
Gate k answers p(y >= h_k); the right branch is "y >= h_k".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rainfall_core.errors import ConfigError

#: The paper's thresholds (mm/h, level order) for each depth it studies.
PRESETS: dict[str, dict[int, tuple[float, ...]]] = {
    "primary": {
        0: (),
        1: (20.0,),
        2: (20.0, 10.0, 40.0),
        3: (20.0, 10.0, 40.0, 5.0, 15.0, 30.0, 60.0),
        4: (20.0, 10.0, 40.0, 5.0, 15.0, 30.0, 60.0, 2.5, 7.5, 12.5, 17.5, 25.0, 35.0, 50.0, 70.0),
    },
    "secondary": {
        0: (),
        3: (112.7, 47.0, 197.0, 21.2, 77.5, 152.5, 246.2),
    },
}


def default_thresholds(depth: int, preset: str = "primary") -> tuple[float, ...]:
    """The paper's thresholds for ``depth`` in the ``"primary"`` or ``"secondary"`` experiment set."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown threshold preset '{preset}' (known: {', '.join(PRESETS)})")
    table = PRESETS[preset]
    if depth not in table:
        raise ConfigError(f"the {preset} preset has no thresholds for depth {depth} "
                          f"(it has depths {', '.join(str(d) for d in sorted(table))}); give the thresholds")
    return table[depth]


def n_gates(depth: int) -> int:
    return 2 ** depth - 1


def n_experts(depth: int) -> int:
    return 2 ** depth


def depth_for(n_thresholds: int) -> int:
    """The depth whose tree has ``n_thresholds`` gates; ConfigError if there is none."""
    depth = round(math.log2(n_thresholds + 1)) if n_thresholds >= 0 else -1
    if depth < 0 or 2 ** depth - 1 != n_thresholds:
        raise ConfigError(f"{n_thresholds} thresholds do not fill a tree: a tree of depth D needs 2^D - 1 "
                          "(0, 1, 3, 7, 15, ...)")
    return depth


def validate_thresholds(thresholds: Sequence[float], depth: int) -> tuple[float, ...]:
    """Check level-order thresholds for a tree of ``depth``; return them as floats.

    Raises ConfigError naming the offending value: wrong count, non-finite or non-positive
    values, a left-subtree value not below its ancestor, a right-subtree value not above it.
    """
    if depth < 0:
        raise ConfigError(f"tree depth must be >= 0, got {depth}")
    try:
        values = tuple(float(v) for v in thresholds)
    except (TypeError, ValueError):
        raise ConfigError(f"thresholds must be numbers, got {list(thresholds)!r}") from None
    K = n_gates(depth)
    if len(values) != K:
        raise ConfigError(f"a tree of depth {depth} needs {K} thresholds (2^{depth} - 1), got {len(values)}: "
                          f"{list(values)}")
    for k, h in enumerate(values):
        if not math.isfinite(h) or h <= 0:
            raise ConfigError(f"threshold {k + 1} (level order) must be a positive number of mm/h, got {h}")
    # Walk down: every node must lie strictly inside the open range its ancestors leave it.
    for k, (lo, hi) in enumerate(gate_ranges(values)):
        h = values[k]
        if not lo < h < hi:
            parent = (k - 1) // 2
            side = "left" if k % 2 == 1 else "right"
            relation = "below" if side == "left" else "above"
            raise ConfigError(
                f"threshold {k + 1} (level order) = {h:g} is in the {side} subtree of threshold {parent + 1} "
                f"= {values[parent]:g} and must lie in ({lo:g}, {'inf' if math.isinf(hi) else f'{hi:g}'}), "
                f"i.e. {relation} its ancestor(s); level order for depth 2 is e.g. [20, 10, 40]")
    return values


def level_order_positions(depth: int) -> tuple[int, ...]:
    """Where each gate's threshold sits among the tree's thresholds sorted ascending.

    The gate tree is a complete binary search tree: the root holds the median, its left subtree
    the lower half, and so on breadth first. Entry k is the index into the ascending list of gate
    k's (level order) threshold: depth 2 gives (1, 0, 2), so [10, 20, 40] becomes [20, 10, 40].
    The one arrangement rule: :func:`level_order` applies it, ``/api/config`` serves it to the page.
    """
    if depth < 0:
        raise ConfigError(f"tree depth must be >= 0, got {depth}")
    out: list[int] = []
    ranges = [(0, n_gates(depth))]
    while ranges:  # breadth first: each range contributes its middle index, then its two halves
        nxt = []
        for lo, hi in ranges:
            if lo < hi:
                mid = (lo + hi) // 2
                out.append(mid)
                nxt += [(lo, mid), (mid + 1, hi)]
        ranges = nxt
    return tuple(out)


def level_order(values: Sequence[float]) -> tuple[float, ...]:
    """Arrange 2^D - 1 distinct thresholds (any order) into the gate tree's level order
    (:func:`level_order_positions`). The result is checked by :func:`validate_thresholds`
    (ConfigError for a count that fills no tree or a repeated value).
    """
    s = sorted(float(v) for v in values)
    depth = depth_for(len(s))
    return validate_thresholds([s[i] for i in level_order_positions(depth)], depth)


def gate_ranges(thresholds: Sequence[float]) -> list[tuple[float, float]]:
    """Target range [lo, hi) of every gate's training samples: root [0, inf), left child
    [lo, h), right child [h, hi) of its parent's range."""
    K = len(thresholds)
    ranges: list[tuple[float, float]] = [(0.0, math.inf)] * K
    for k in range(K):
        lo, hi = ranges[k]
        h = thresholds[k]
        for child, rng in ((2 * k + 1, (lo, h)), (2 * k + 2, (h, hi))):
            if child < K:
                ranges[child] = rng
    return ranges


def expert_ranges(thresholds: Sequence[float]) -> np.ndarray:
    """(M, 2) [lo, hi) of each expert (sorted thresholds with 0 and inf at the ends), mm/h."""
    edges = np.concatenate([[0.0], np.sort(np.asarray(thresholds, dtype=np.float64)), [np.inf]])
    return np.stack([edges[:-1], edges[1:]], axis=1)


def in_range(y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Mask of y in [lo, hi); the lowest range also takes y < 0 is never needed (y >= 0)."""
    return (y >= lo) & (y < hi)


def subtree_alive(depth: int, expert_alive: np.ndarray) -> np.ndarray:
    """(K,) True where at least one expert below gate k is alive."""
    K = n_gates(depth)
    alive = np.zeros(K, dtype=bool)
    for k in range(K):
        level = int(math.floor(math.log2(k + 1)))
        pos = k - (2 ** level - 1)
        span = 2 ** (depth - level)
        alive[k] = bool(np.any(expert_alive[pos * span : (pos + 1) * span]))
    return alive


def routing(depth: int, expert_alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How each gate routes given which experts are alive.

    Returns:
        mode (K,) int: 0 = use the trained gate, 1 = send everything right (left subtree dead),
        2 = send everything left (right subtree dead), 3 = dead (nothing alive below).
        child_alive (K, 2) bool: left / right subtree alive.
    """
    K = n_gates(depth)
    node_alive = np.concatenate([subtree_alive(depth, expert_alive), np.asarray(expert_alive, dtype=bool)])
    mode = np.zeros(K, dtype=np.int64)
    child = np.zeros((K, 2), dtype=bool)
    for k in range(K):
        left, right = node_alive[2 * k + 1], node_alive[2 * k + 2]
        child[k] = (left, right)
        mode[k] = 0 if (left and right) else 1 if right else 2 if left else 3
    return mode, child


def leaf_weights(gate_probs: np.ndarray, depth: int) -> np.ndarray:
    """Propagate p(y >= h_k) (N, K) down the tree: (N, M) leaf probabilities.

    Leaf probability = product of the gate decisions on its path (right branch = p(y >= h)).
    """
    N = gate_probs.shape[0]
    w = np.ones((N, 1))
    for level in range(depth):
        first = 2 ** level - 1
        p = gate_probs[:, first : first + 2 ** level]  # (N, 2^level), level order = left to right
        w = np.stack([w * (1.0 - p), w * p], axis=2).reshape(N, 2 * p.shape[1])
    return w
