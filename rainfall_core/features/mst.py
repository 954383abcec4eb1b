"""Exact Euclidean minimum spanning tree (EMST) of a 3-D point cloud, fast in pure numpy/scipy.

Algorithm (exact, no approximation):

1. Duplicate points are merged: a duplicate joins the tree with a zero-length edge, so the MST
   length of the distinct points is the MST length of the cloud.
2. Fixed-radius graph: every pair closer than ``r`` (a kd-tree ``query_pairs``), ``r`` being the
   median distance to the 6th nearest neighbour of a sample of points. Kruskal's algorithm on this
   graph (``scipy.sparse.csgraph.minimum_spanning_tree``) yields exactly the EMST edges shorter
   than ``r``: up to length ``r`` the radius graph holds every edge of the complete graph, and
   Kruskal only ever looks at edges in increasing order.
3. The remaining components are joined by Boruvka rounds: each component except the largest picks
   its shortest edge to another component. For a component of ``s`` points the nearest foreign
   point of each member is among its ``s`` nearest neighbours, so one k-NN query per round answers
   it exactly; a large non-giant component queries a kd-tree of all other points instead.
4. The tree is the MST of all selected edges (which also settles ties between equal lengths).

Unlike a Delaunay-based EMST this has no trouble with degenerate input (coplanar or collinear
points, lattices); clouds of at most ``DENSE_MAX`` points use a dense distance matrix.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

#: Clouds up to this many distinct points are solved on the dense distance matrix.
DENSE_MAX = 48
#: Largest k of a k-NN query in a Boruvka round; bigger components query a complement tree.
_KNN_MAX = 64


def _dense_edges(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(p)
    d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    mst = minimum_spanning_tree(np.triu(d, 1)).tocoo()
    return mst.row.astype(np.int64), mst.col.astype(np.int64), mst.data.astype(np.float64) if n else np.zeros(0)


def _radius(tree: cKDTree, p: np.ndarray) -> float:
    n = len(p)
    sample = p[:: max(1, n // 128)]
    d, _ = tree.query(sample, k=min(7, n))
    r = float(np.median(d[:, -1]))
    return r if r > 0 and np.isfinite(r) else float(np.max(np.ptp(p, axis=0)))


def _boruvka_round(tree: cKDTree, p: np.ndarray, labels: np.ndarray, ncomp: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shortest edge from every component except the largest to any other component."""
    sizes = np.bincount(labels, minlength=ncomp)
    giant = int(np.argmax(sizes))
    small = sizes <= _KNN_MAX - 1
    small[giant] = False
    ei, ej, ew = [], [], []
    member_size = np.where(small[labels], sizes[labels], 0)
    # One k-NN query per size class (k = next power of two >= size + 1): a point of a component of
    # s points has its nearest foreign point among its s nearest neighbours (self excluded).
    lo = 1
    while lo <= _KNN_MAX - 1:
        hi = 2 * lo
        members = np.flatnonzero((member_size >= lo) & (member_size < hi))
        lo = hi
        if not members.size:
            continue
        k = min(hi + 1, len(p))
        d, idx = tree.query(p[members], k=k)
        d, idx = d.reshape(len(members), -1), idx.reshape(len(members), -1)
        foreign = labels[idx] != labels[members][:, None]
        first = np.argmax(foreign, axis=1)
        rows = np.arange(len(members))
        cand_d, cand_j = d[rows, first], idx[rows, first]
        comp = labels[members]
        order = np.lexsort((cand_d, comp))
        keep = np.ones(len(order), bool)
        keep[1:] = comp[order][1:] != comp[order][:-1]
        best = order[keep]
        ei.append(members[best]); ej.append(cand_j[best]); ew.append(cand_d[best])
    for c in np.flatnonzero(~small):
        if c == giant:
            continue
        inside = labels == c
        others = np.flatnonzero(~inside)
        d, j = cKDTree(p[others]).query(p[inside], k=1)
        b = int(np.argmin(d))
        ei.append(np.flatnonzero(inside)[b:b + 1]); ej.append(others[j[b:b + 1]]); ew.append(d[b:b + 1])
    return np.concatenate(ei), np.concatenate(ej), np.concatenate(ew)


def emst_edges(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exact Euclidean MST of ``points``.

    Args:
        points: (P, D) coordinates (metres), any float type; duplicates allowed.

    Returns:
        ``edges`` (P-1, 2) int64 indices into ``points`` and ``lengths`` (P-1,) float64 metres
        (zero-length edges join duplicates). P < 2 gives empty arrays.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2:
        raise ValueError(f"points must be (P, D), got shape {pts.shape}")
    if len(pts) < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    # Sort rows lexicographically; a row equal to its predecessor is a duplicate of the run's first.
    order = np.lexsort(pts.T[::-1])
    srt = pts[order]
    new_run = np.ones(len(pts), bool)
    new_run[1:] = np.any(srt[1:] != srt[:-1], axis=1)
    if new_run.all():
        i, j, w = _unique_emst(pts)
        return np.stack([i, j], axis=1).astype(np.int64), w
    run_first = order[new_run]                    # index (in points) of each distinct point
    owner = run_first[np.cumsum(new_run) - 1]     # for every sorted row, its run's first index
    dup_edges = np.stack([owner[~new_run], order[~new_run]], axis=1)
    i, j, w = _unique_emst(pts[run_first])
    edges = np.concatenate([np.stack([run_first[i], run_first[j]], axis=1), dup_edges]).astype(np.int64)
    return edges, np.concatenate([w, np.zeros(len(dup_edges))])


def _unique_emst(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(p)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if n <= DENSE_MAX:
        return _dense_edges(p)
    tree = cKDTree(p)
    pairs = tree.query_pairs(_radius(tree, p), output_type="ndarray")
    pairs = pairs[np.argsort(pairs[:, 0], kind="stable")]  # each pair once, i < j; CSR wants rows sorted
    w = np.sqrt(((p[pairs[:, 0]] - p[pairs[:, 1]]) ** 2).sum(1))
    indptr = np.searchsorted(pairs[:, 0], np.arange(n + 1))
    forest_csr = minimum_spanning_tree(csr_matrix((w, pairs[:, 1], indptr), shape=(n, n)))
    ncomp, labels = connected_components(forest_csr, directed=False)
    forest = forest_csr.tocoo()
    ei, ej, ew = [forest.row.astype(np.int64)], [forest.col.astype(np.int64)], [forest.data]
    extra = False
    while ncomp > 1:
        extra = True
        bi, bj, bw = _boruvka_round(tree, p, labels, ncomp)
        ei.append(bi); ej.append(bj); ew.append(bw)
        # Relabel on the contracted graph (one node per component): far smaller than the cloud.
        merged = coo_matrix((np.ones(len(bi)), (labels[bi], labels[bj])), shape=(ncomp, ncomp))
        ncomp, relabel = connected_components(merged, directed=False)
        labels = relabel[labels]
    i, j, w = np.concatenate(ei), np.concatenate(ej), np.concatenate(ew)
    if extra:
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        _, keep = np.unique(lo * n + hi, return_index=True)  # two components may pick the same pair
        i, j, w = lo[keep], hi[keep], w[keep]
        if len(i) != n - 1:  # ties between Boruvka picks closed a cycle: keep a spanning tree of them
            t = minimum_spanning_tree(coo_matrix((w, (i, j)), shape=(n, n))).tocoo()
            i, j, w = t.row.astype(np.int64), t.col.astype(np.int64), t.data
    return i, j, w


def emst_length(points: np.ndarray) -> float:
    """Total length (metres) of the exact Euclidean MST of ``points`` (P, D); 0 for P < 2."""
    return float(emst_edges(points)[1].sum())


def prim_dense_mst_length(points: np.ndarray) -> float:
    """Total MST length by textbook Prim on the dense distance matrix: O(P^2) time and memory.

    The reference the exact fast MST is tested and benchmarked against (the paper's authors
    compute it this way); not used on the feature path. ``points`` (P, 3) in m; returns m.
    """
    from scipy.spatial.distance import cdist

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
