"""Exact Euclidean minimum spanning tree (EMST) of a point cloud, compiled with numba.

Algorithm (exact, no approximation):

- Up to :data:`DENSE_MAX` points: Prim's algorithm on distances computed on the fly (O(P^2)
  time, O(P) memory, two SIMD sweeps per added point); at these sizes it beats the tree.
- Above: Boruvka's algorithm over a kd-tree. Every round, each component finds its shortest edge
  to another component by one nearest-foreign-neighbour search per member point: the search
  skips kd-tree nodes whose points all lie in the member's own component and nodes farther than
  the component's best edge so far (a bound shared by all its members, so it tightens as the
  round goes). Before any search, every point's few nearest neighbours are listed once; a point
  whose nearest foreign point is in its list (nearer than the list's last entry) or is the one
  its last search found needs no search at all. All chosen edges are added (union-find drops the second copy of an edge two
  components both chose); each round at least halves the number of components.

Ties: edges are compared by (squared length, smaller index, larger index), a strict total order,
so Boruvka's picks never close a cycle even on lattices with thousands of equal edges, and the
tree is an MST of the plain lengths. Duplicate points need no special case: they are joined by
zero-length edges like any other nearest neighbours. Distances are computed in float64 in one
fixed order, so the same pair always gets the same length.

The kernels are compiled on first use and cached on disk by numba (``cache=True``); the first
call in a fresh environment takes a few seconds, later processes load the machine code.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rainfall_core import interrupts

#: Clouds up to this many points are solved by dense Prim: its SIMD sweeps beat the kd-tree
#: Boruvka up to about 3,500-4,500 points on real rain frames, clustered and uniform ones alike
#: (measured on the project's 2-core x86 machine with benchmarks/bench_features.py, whose
#: ``crossover`` section times both kernels side by side from 1,000 to 5,000 points; around the
#: switch the two are within ~10 % of each other).
DENSE_MAX = 4000
#: Points per kd-tree leaf.
_LEAF_SIZE = 16
#: Neighbours listed per point once; later rounds look there before searching the tree.
_K_NEAR = 5


#: Bit pattern of the largest int64; above the bits of every squared distance, +inf included.
_INT64_MAX = np.int64(0x7FFFFFFFFFFFFFFF)


@njit(cache=True, nogil=True)
def _prim(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense Prim on (P, 3) points: (i (P-1,), j (P-1,), squared lengths (P-1,)).

    The points not yet in the tree are kept packed at the front of per-axis arrays (the one
    added is swapped with the last). Each step is two sweeps that LLVM turns into SIMD code:

    - the update of every outside point's squared distance to the tree (``key``) and nearest
      tree point (``via``) by the point just added: a compare and two conditional stores, no
      reduction, so it vectorizes (masked stores) without any fast-math flag (plain IEEE
      float64, the same rounding as scalar code);
    - the smallest key, found as the smallest of the keys' int64 bit patterns: squared
      distances are non-negative (+0.0, never -0.0, up to +inf), and such doubles order exactly
      like their bit patterns; an integer min reduction vectorizes, a float one does not
      (LLVM would need fast-math, which this module never uses). A scan for the first key with
      those bits gives the point.

    About 3x faster than one scalar sweep doing both (measured with bench_features.py).
    """
    n = p.shape[0]
    m = n - 1
    rx, ry, rz = np.empty(m), np.empty(m), np.empty(m)
    key = np.full(m, np.inf)  # squared distance of each outside point to the tree
    key_bits = key.view(np.int64)  # the same memory read as integers (same order, see above)
    via = np.zeros(m, np.int64)  # its nearest tree point
    ids = np.empty(m, np.int64)
    for t in range(m):
        rx[t], ry[t], rz[t], ids[t] = p[t + 1, 0], p[t + 1, 1], p[t + 1, 2], t + 1
    ei, ej, ew = np.empty(n - 1, np.int64), np.empty(n - 1, np.int64), np.empty(n - 1)
    u, ux, uy, uz = 0, p[0, 0], p[0, 1], p[0, 2]
    for k in range(n - 1):
        for t in range(m):
            dx, dy, dz = rx[t] - ux, ry[t] - uy, rz[t] - uz
            d = dx * dx + dy * dy + dz * dz
            if d < key[t]:
                key[t] = d
                via[t] = u
        best = _INT64_MAX
        for t in range(m):
            best = min(best, key_bits[t])
        b = 0
        while key_bits[b] != best:
            b += 1
        ei[k], ej[k], ew[k] = via[b], ids[b], key[b]
        u, ux, uy, uz = ids[b], rx[b], ry[b], rz[b]
        m -= 1
        rx[b], ry[b], rz[b], key[b], via[b], ids[b] = rx[m], ry[m], rz[m], key[m], via[m], ids[m]
    return ei, ej, ew


@njit(cache=True, nogil=True)
def _build_kdtree(p: np.ndarray, leaf_size: int):
    """kd-tree over ``p`` (P, 3): median splits (quickselect) on the widest axis.

    Returns ``perm`` (P,) (tree order -> index into ``p``), ``c`` (3, P) the coordinates in tree
    order (one row per axis, so that searches read memory in sequence), per node ``start``/``end``
    into the tree order, ``left``/``right`` children (-1 for a leaf; children come after their
    parent) and the bounding box ``lo``/``hi`` (nodes, 3).
    """
    n = p.shape[0]
    c = np.empty((3, n))
    for i in range(n):
        c[0, i], c[1, i], c[2, i] = p[i, 0], p[i, 1], p[i, 2]
    perm = np.arange(n)
    max_nodes = 2 * n + 1  # every leaf holds a point: at most n leaves, 2n - 1 nodes
    start = np.empty(max_nodes, np.int64)
    end = np.empty(max_nodes, np.int64)
    left = np.full(max_nodes, -1, np.int64)
    right = np.full(max_nodes, -1, np.int64)
    lo = np.empty((max_nodes, 3))
    hi = np.empty((max_nodes, 3))
    start[0], end[0] = 0, n
    count = 1
    stack = np.empty(max_nodes, np.int64)
    stack[0] = 0
    top = 1
    while top:
        top -= 1
        node = stack[top]
        s, e = start[node], end[node]
        for d in range(3):
            a, b = np.inf, -np.inf
            for k in range(s, e):
                a = min(a, c[d, k])
                b = max(b, c[d, k])
            lo[node, d], hi[node, d] = a, b
        if e - s <= leaf_size:
            continue
        axis = 0
        for d in range(1, 3):
            if hi[node, d] - lo[node, d] > hi[node, axis] - lo[node, axis]:
                axis = d
        m = (s + e) // 2
        # Quickselect of the median on that axis (Hoare partitions), moving whole points.
        l0, h0 = s, e - 1
        while h0 > l0:
            pivot = c[axis, (l0 + h0) // 2]
            i, j = l0, h0
            while i <= j:
                while c[axis, i] < pivot:
                    i += 1
                while c[axis, j] > pivot:
                    j -= 1
                if i <= j:
                    for d in range(3):
                        c[d, i], c[d, j] = c[d, j], c[d, i]
                    perm[i], perm[j] = perm[j], perm[i]
                    i += 1
                    j -= 1
            if m <= j:
                h0 = j
            elif m >= i:
                l0 = i
            else:
                break
        start[count], end[count] = s, m
        start[count + 1], end[count + 1] = m, e
        stack[top], stack[top + 1] = count, count + 1
        top += 2
        left[node], right[node] = count, count + 1
        count += 2
    return perm, c, start[:count], end[:count], left[:count], right[:count], lo[:count], hi[:count]


@njit(cache=True, nogil=True)
def _find(parent: np.ndarray, a: int) -> int:
    root = a
    while parent[root] != root:
        root = parent[root]
    while parent[a] != root:  # path compression
        parent[a], a = root, parent[a]
    return root


@njit(cache=True, nogil=True, inline="always")
def _box_dist2(qx: float, qy: float, qz: float, lo: np.ndarray, hi: np.ndarray, node: int) -> float:
    """Squared distance from point (qx, qy, qz) to the bounding box of ``node`` (0 inside)."""
    # Branch-free: which side of the box the point lies on is unpredictable.
    tx = max(lo[node, 0] - qx, 0.0, qx - hi[node, 0])
    ty = max(lo[node, 1] - qy, 0.0, qy - hi[node, 1])
    tz = max(lo[node, 2] - qz, 0.0, qz - hi[node, 2])
    return tx * tx + ty * ty + tz * tz


@njit(cache=True, nogil=True, inline="always")
def _offer(best_d: np.ndarray, best_a: np.ndarray, best_b: np.ndarray, c: int, d: float, i: int, j: int) -> None:
    """Keep edge (i, j) of squared length d as component c's best if it is smaller in the order
    (squared length, smaller index, larger index)."""
    a, b = (i, j) if i < j else (j, i)
    if d < best_d[c] or (d == best_d[c] and (a < best_a[c] or (a == best_a[c] and b < best_b[c]))):
        best_d[c], best_a[c], best_b[c] = d, a, b


@njit(cache=True, nogil=True)
def _knn(x: np.ndarray, y: np.ndarray, z: np.ndarray, start: np.ndarray, end: np.ndarray, left: np.ndarray,
         right: np.ndarray, lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest other points of every point (tree order): indices (P, k), squared distances (P, k), nearest first."""
    n = len(x)
    kd = np.full((n, k), np.inf)
    kj = np.full((n, k), n, np.int64)
    stack = np.empty(len(start) + 64, np.int64)
    stack_d = np.empty(len(start) + 64)
    for i in range(n):
        qx, qy, qz = x[i], y[i], z[i]
        stack[0], stack_d[0] = 0, 0.0
        top = 1
        while top:
            top -= 1
            if stack_d[top] > kd[i, k - 1]:
                continue
            node = stack[top]
            if left[node] < 0:
                for j in range(start[node], end[node]):
                    dx, dy, dz = x[j] - qx, y[j] - qy, z[j] - qz
                    d = dx * dx + dy * dy + dz * dz
                    if d < kd[i, k - 1] and j != i:
                        m = k - 1
                        while m > 0 and kd[i, m - 1] > d:
                            kd[i, m], kj[i, m] = kd[i, m - 1], kj[i, m - 1]
                            m -= 1
                        kd[i, m], kj[i, m] = d, j
                continue
            l, r = left[node], right[node]
            dl = _box_dist2(qx, qy, qz, lo, hi, l)
            dr = _box_dist2(qx, qy, qz, lo, hi, r)
            if dl < dr:
                l, r, dl, dr = r, l, dr, dl
            if dl <= kd[i, k - 1]:
                stack[top], stack_d[top] = l, dl
                top += 1
            if dr <= kd[i, k - 1]:
                stack[top], stack_d[top] = r, dr
                top += 1
    return kj, kd


@njit(cache=True, nogil=True)
def _boruvka(p: np.ndarray, leaf_size: int, k_near: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boruvka over a kd-tree: (i (P-1,), j (P-1,), squared lengths (P-1,)), indices into ``p``."""
    perm, c, start, end, left, right, lo, hi = _build_kdtree(p, leaf_size)
    n = p.shape[0]
    x, y, z = c[0], c[1], c[2]
    n_nodes = len(start)
    parent = np.arange(n)
    label = np.arange(n)  # component of each point (tree order): its union-find root
    node_label = np.empty(n_nodes, np.int64)  # the component of all a node's points, or -1
    # Per point: a lower bound of the squared distance to its nearest foreign point (components
    # only grow, so it stays valid in later rounds) and that point when the bound is exact.
    lower = np.zeros(n)
    near = np.full(n, -1, np.int64)
    best_d = np.empty(n)
    best_a = np.empty(n, np.int64)
    best_b = np.empty(n, np.int64)
    ei = np.empty(n - 1, np.int64)
    ej = np.empty(n - 1, np.int64)
    ew = np.empty(n - 1, np.float64)
    n_edges = 0
    stack = np.empty(n_nodes + 64, np.int64)
    stack_d = np.empty(n_nodes + 64)
    kn = min(k_near, n - 1)
    knn_j, knn_d = _knn(x, y, z, start, end, left, right, lo, hi, kn)
    knn_at = np.zeros(n, np.int64)  # per point: its list entries before this are in its component
    resolved = np.zeros(n, np.bool_)
    while n_edges < n - 1:
        # Children come after their parent, so a reverse sweep labels nodes bottom-up.
        for node in range(n_nodes - 1, -1, -1):
            if left[node] < 0:
                c = label[start[node]]
                for k in range(start[node] + 1, end[node]):
                    if label[k] != c:
                        c = -1
                        break
                node_label[node] = c
            else:
                a, b = node_label[left[node]], node_label[right[node]]
                node_label[node] = a if a == b else -1
        for k in range(n):
            best_d[k] = np.inf
            best_a[k] = n
            best_b[k] = n
        # Points whose nearest foreign point is known without a search (still the one found last
        # round, or the first foreign one in the k-NN list) give their components tight bounds
        # first, so that most interior points are skipped below.
        for i in range(n):
            c = label[i]
            j = near[i]
            if j >= 0 and label[j] != c:
                resolved[i] = True
                _offer(best_d, best_a, best_b, c, lower[i], i, j)
                continue
            resolved[i] = False
            near[i] = -1
            m = knn_at[i]
            while m < kn and label[knn_j[i, m]] == c:
                m += 1  # own-component neighbours stay own: never scanned again
            knn_at[i] = m
            if m == kn:
                lower[i] = max(lower[i], knn_d[i, kn - 1])
                continue
            d, j = knn_d[i, m], knn_j[i, m]
            for mm in range(m + 1, kn):  # equally near foreign points: the smallest index wins
                if knn_d[i, mm] != d:
                    break
                if label[knn_j[i, mm]] != c and knn_j[i, mm] < j:
                    j = knn_j[i, mm]
            # Exact if nearer than the k-th neighbour (every unlisted point is at least that far).
            if d < knn_d[i, kn - 1] or kn == n - 1:
                resolved[i] = True
                lower[i], near[i] = d, j
                _offer(best_d, best_a, best_b, c, d, i, j)
            else:
                lower[i] = max(lower[i], d)
        for i in range(n):
            c = label[i]
            if resolved[i] or lower[i] > best_d[c]:
                continue  # its every foreign point is farther than the component's best edge
            # Nearest foreign point of i, ties to the smallest index (the smallest edge of i in
            # the order), searching only where it could beat the component's best edge.
            qx, qy, qz = x[i], y[i], z[i]
            own_d, own_j = np.inf, n
            bound = best_d[c]
            stack[0] = 0
            stack_d[0] = 0.0
            top = 1
            while top:
                top -= 1
                if stack_d[top] > bound:
                    continue  # the bound tightened since the node was pushed
                node = stack[top]
                if left[node] < 0:
                    for j in range(start[node], end[node]):
                        if label[j] == c:
                            continue
                        dx, dy, dz = x[j] - qx, y[j] - qy, z[j] - qz
                        d = dx * dx + dy * dy + dz * dz
                        if d < own_d or (d == own_d and j < own_j):
                            own_d, own_j = d, j
                            if d < bound:
                                bound = d
                    continue
                l, r = left[node], right[node]
                dl = _box_dist2(qx, qy, qz, lo, hi, l)
                dr = _box_dist2(qx, qy, qz, lo, hi, r)
                if dl < dr:  # nearer child pushed last, so that it is searched first
                    l, r, dl, dr = r, l, dr, dl
                if dl <= bound and node_label[l] != c:
                    stack[top], stack_d[top] = l, dl
                    top += 1
                if dr <= bound and node_label[r] != c:
                    stack[top], stack_d[top] = r, dr
                    top += 1
            # Every unsearched node is farther than the bound: own_d is exact if within it.
            if own_j < n:
                _offer(best_d, best_a, best_b, c, own_d, i, own_j)
            if own_d <= best_d[c]:
                lower[i], near[i] = own_d, own_j
            else:
                lower[i], near[i] = max(lower[i], best_d[c]), -1
        for c in range(n):
            if best_a[c] == n or label[c] != c:
                continue
            a, b = best_a[c], best_b[c]
            ra, rb = _find(parent, a), _find(parent, b)
            if ra != rb:  # the same edge chosen by both of its components: added once
                parent[ra] = rb
                ei[n_edges], ej[n_edges], ew[n_edges] = perm[a], perm[b], best_d[c]
                n_edges += 1
        for k in range(n):
            label[k] = _find(parent, k)
    return ei, ej, ew


def emst_edges(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exact Euclidean MST of ``points``.

    Args:
        points: (P, D) coordinates (metres), D <= 3, any float type, finite; duplicates allowed.

    Returns:
        ``edges`` (P-1, 2) int64 indices into ``points`` and ``lengths`` (P-1,) float64 metres
        (zero-length edges join duplicates). P < 2 gives empty arrays.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] > 3:
        raise ValueError(f"points must be (P, D) with D <= 3, got shape {pts.shape}")
    if len(pts) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite (NaN or infinite coordinates given)")
    if pts.shape[1] < 3:  # the kernels are 3-D; zero extra axes change no distance
        pts = np.hstack([pts, np.zeros((len(pts), 3 - pts.shape[1]))])
    pts = np.ascontiguousarray(pts)
    with interrupts.deferred():  # a Ctrl-C inside numba's dispatch would be lost or a SystemError
        i, j, w2 = _prim(pts) if len(pts) <= DENSE_MAX else _boruvka(pts, _LEAF_SIZE, _K_NEAR)
    return np.stack([i, j], axis=1), np.sqrt(w2)


def emst_length(points: np.ndarray) -> float:
    """Total length (metres) of the exact Euclidean MST of ``points`` (P, D); 0 for P < 2."""
    return float(emst_edges(points)[1].sum())

