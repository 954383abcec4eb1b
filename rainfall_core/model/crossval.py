"""Grouped cross-validation folds over the training split of a regression problem.

Windows overlap (10 s windows start 1 s apart, so neighbours share 90 % of their frames) and the
windows of one constant-rate segment share its rain, so folds made of random windows leak: the
held-out windows' near-twins are in the training folds. Folds here are made of whole groups:

1. the problem's ``group_train`` (segment ids, written by ``rainfall features``), if it names at
   least two groups;
2. else ``source_train`` (recordings), if there are at least two;
3. else contiguous time blocks (by ``t_train``, else row order), one per fold. Only the few
   windows at a block border overlap the neighbouring block.

With more groups than folds, groups are sorted by their median target and dealt out stratum by
stratum (a seeded permutation inside each stratum of ``n_folds`` groups), so every fold spans the
range of rates and no fold is left to extrapolate to rates it never saw in training.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import DataError
from rainfall_core.problem import RegressionProblem

#: Default number of folds.
DEFAULT_FOLDS = 5


@dataclass(frozen=True)
class Folds:
    """Test-index arrays of each fold into the training split, and how they were grouped.

    Attributes:
        test: one (n_k,) int array per fold; together they partition range(N) exactly.
        groups: (N,) str, the group of each training window.
        kind: ``"segments"``, ``"recordings"`` or ``"time blocks"``.
    """

    test: tuple[np.ndarray, ...]
    groups: np.ndarray
    kind: str

    @property
    def n_folds(self) -> int:
        return len(self.test)

    @property
    def n_groups(self) -> int:
        return int(len(np.unique(self.groups)))

    def train(self, k: int) -> np.ndarray:
        """(N - n_k,) indices of the windows fold ``k`` trains on."""
        mask = np.ones(len(self.groups), dtype=bool)
        mask[self.test[k]] = False
        return np.flatnonzero(mask)

    def describe(self) -> str:
        return f"{self.n_folds} folds of whole {self.kind} ({self.n_groups} {self.kind})"

    def to_dict(self) -> dict:
        return {"n_folds": self.n_folds, "kind": self.kind, "n_groups": self.n_groups,
                "fold_sizes": [int(len(t)) for t in self.test]}


def training_groups(problem: RegressionProblem, n_folds: int = DEFAULT_FOLDS) -> tuple[np.ndarray, str]:
    """(N,) str group of every training window and the kind of grouping (see module docstring)."""
    for arr, kind in ((problem.group_train, "segments"), (problem.source_train, "recordings")):
        if arr is not None:
            g = np.asarray(arr).astype(str)
            if len(np.unique(g[g != ""])) >= 2 and np.all(g != ""):
                return g, kind
    n = len(problem.y_train)
    order = np.argsort(problem.t_train, kind="stable") if problem.t_train is not None else np.arange(n)
    block = np.empty(n, dtype=np.int64)
    block[order] = np.arange(n) * max(1, min(n_folds, n)) // max(n, 1)
    return np.array([f"block {b + 1}" for b in block]), "time blocks"


def grouped_folds(groups: np.ndarray, y: np.ndarray, n_folds: int = DEFAULT_FOLDS, *, seed: int = 0,
                  kind: str = "segments") -> Folds:
    """Folds of whole groups, stratified by the groups' median target (see module docstring).

    Args:
        groups: (N,) group label of every window.
        y: (N,) targets, mm/h.
        n_folds: wanted folds; fewer when there are fewer groups (at least 2 groups needed).
    """
    groups = np.asarray(groups).astype(str)
    y = np.asarray(y, dtype=np.float64)
    if n_folds < 2:
        raise DataError(f"cross-validation needs at least 2 folds, got {n_folds}")
    names, inverse = np.unique(groups, return_inverse=True)
    G = len(names)
    if G < 2:
        raise DataError(f"cross-validation needs at least 2 groups of windows, the training split has {G}")
    k = min(n_folds, G)
    medians = np.array([np.median(y[inverse == g]) for g in range(G)])
    by_rate = np.argsort(medians, kind="stable")
    rng = np.random.default_rng(seed)
    fold_of_group = np.empty(G, dtype=np.int64)
    for start in range(0, G, k):  # one stratum of k neighbouring rates: one group to each fold
        stratum = by_rate[start:start + k]
        fold_of_group[stratum] = rng.permutation(k)[:len(stratum)]
    fold = fold_of_group[inverse]
    test = tuple(np.flatnonzero(fold == f) for f in range(k) if np.any(fold == f))
    return Folds(test=test, groups=groups, kind=kind)


def make_folds(problem: RegressionProblem, n_folds: int = DEFAULT_FOLDS, *, seed: int = 0) -> Folds:
    """Grouped folds over ``problem``'s training split."""
    groups, kind = training_groups(problem, n_folds)
    if len(problem.y_train) < 2:
        raise DataError(f"{problem.origin}: cross-validation needs at least 2 training windows")
    return grouped_folds(groups, problem.y_train, n_folds, seed=seed, kind=kind)
