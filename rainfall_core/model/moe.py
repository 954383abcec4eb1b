"""The probabilistic mixture-of-experts tree (paper Sec. III): training and vectorized inference.

Training (as in the paper and its authors' implementation): gate k learns p(y >= h_k) only from the
samples whose target lies in
its node's range (root [0, inf), children split their parent's range at its threshold), with the
smaller class brought up to the size of the larger by duplicating randomly drawn samples (seeded);
expert m learns from the samples in its range [h_(m-1), h_m). Each node fits its own polynomial
basis. A node without samples (or a gate whose range holds one class) is dead: it has no model,
gates route around it, and dead experts get weight 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.special import expit

from rainfall_core import settings as S
from rainfall_core.errors import ConfigError, DataError
from rainfall_core.model import mixture, tree
from rainfall_core.model._threads import single_blas_thread
from rainfall_core.model.basis import PolynomialBasis
from rainfall_core.model.posterior import MixturePosterior
from rainfall_core.model.vb_linear import VBLinearRegression
from rainfall_core.model.vb_logistic import VBLogisticRegression

#: progress(done, total, message): called after each trained node; may raise to abort training.
ProgressCallback = Callable[[int, int, str], None]

# Rows per inference chunk: bounds the (chunk, P) basis matrices to a few tens of MB.
_CHUNK = 8192


@dataclass
class GateNode:
    """One gate: its basis and logistic model (None when dead), and how it was trained."""

    index: int
    threshold: float
    range: tuple[float, float]
    basis: PolynomialBasis | None = None
    model: VBLogisticRegression | None = None
    n_samples: int = 0
    n_balanced: int = 0
    reason: str = ""

    @property
    def trained(self) -> bool:
        return self.model is not None


@dataclass
class ExpertNode:
    """One expert: its basis and linear model (None when dead), and how it was trained."""

    index: int
    range: tuple[float, float]
    basis: PolynomialBasis | None = None
    model: VBLinearRegression | None = None
    n_samples: int = 0
    reason: str = ""

    @property
    def trained(self) -> bool:
        return self.model is not None


class MixtureOfExperts:
    """A depth-D tree of variational logistic gates over 2^D variational linear experts.

    Args:
        depth: tree depth D >= 0 (0 = one expert).
        thresholds: 2^D - 1 gate thresholds in level order, mm/h (default: the paper's primary
            set for ``depth``, e.g. depth 2 -> [20, 10, 40]).
        degree: polynomial basis degree of every node.
        max_iter, tol: variational iterations cap and lower-bound tolerance (nats).
        prior: (a0, b0, c0, d0): Gamma shape/rate of the weight precision alpha (gates and
            experts) and of the expert noise precision beta.
        seed: seeds the class-balancing duplication.
        support: (lo, hi) rain-rate support of the mixture, mm/h.
        window_rel, window_floor_mmh: the prediction window +-max(rel * y, floor).
    """

    #: The rule of each constructor keyword, in the settings home; checked once, in ``__init__``.
    _parameter_constraints: ClassVar[S.Constraints] = {
        "depth": S.DEPTH, "degree": S.DEGREE, "max_iter": S.MAX_ITER, "tol": S.TOL, "prior": S.PRIOR,
        "seed": S.MODEL_SEED, "support": S.SUPPORT_MMH, "window_rel": S.WINDOW_REL,
        "window_floor_mmh": S.WINDOW_FLOOR_MMH,
    }

    def __init__(self, depth: int = S.DEPTH.default, thresholds: Sequence[float] | None = None, *,
                 degree: int = S.DEGREE.default, max_iter: int = S.MAX_ITER.default, tol: float = S.TOL.default,
                 prior: Sequence[float] = S.PRIOR.default, seed: int = S.MODEL_SEED.default,
                 support: Sequence[float] = S.SUPPORT_MMH.default, window_rel: float = S.WINDOW_REL.default,
                 window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default) -> None:
        checked = S.check_params(self._parameter_constraints, {
            "depth": depth, "degree": degree, "max_iter": max_iter, "tol": tol, "prior": prior, "seed": seed,
            "support": support, "window_rel": window_rel, "window_floor_mmh": window_floor_mmh}, "model settings")
        self.depth: int = checked["depth"]
        self.thresholds: tuple[float, ...] = tree.validate_thresholds(
            tree.default_thresholds(self.depth) if thresholds is None else thresholds, self.depth)
        self.degree: int = checked["degree"]
        self.max_iter: int = checked["max_iter"]
        self.tol: float = checked["tol"]
        self.prior: tuple[float, float, float, float] = checked["prior"]
        self.seed: int = checked["seed"]
        self.support: tuple[float, float] = checked["support"]
        self.window_rel: float = checked["window_rel"]
        self.window_floor_mmh: float = checked["window_floor_mmh"]
        self.gates_: list[GateNode] = []
        self.experts_: list[ExpertNode] = []
        self.feature_names_: tuple[str, ...] = ()
        self.training_metrics_: dict[str, Any] = {}
        self._fitted = False
        self._folded_cache: tuple[PolynomialBasis | None, np.ndarray, dict[tuple[str, int], slice]] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def n_gates(self) -> int:
        return tree.n_gates(self.depth)

    @property
    def n_experts(self) -> int:
        return tree.n_experts(self.depth)

    @property
    def thresholds_(self) -> tuple[float, ...]:
        return self.thresholds

    @property
    def expert_ranges_(self) -> np.ndarray:
        """(M, 2) [lo, hi) target range of each expert, mm/h."""
        return tree.expert_ranges(self.thresholds)

    @property
    def gate_alive_(self) -> np.ndarray:
        """(K,) bool: the gate has a trained model."""
        return np.array([g.trained for g in self.gates_], dtype=bool)

    @property
    def expert_alive_(self) -> np.ndarray:
        """(M,) bool: the expert has a trained model."""
        return np.array([e.trained for e in self.experts_], dtype=bool)

    @property
    def lower_bound_(self) -> float:
        """Sum of the trained nodes' variational lower bounds (nats): each expert's bounds
        log p(y | X) of its range's samples, each gate's the log-likelihood of its (class-balanced)
        labels; the Bayesian evidence of the fitted tree, up to the gates' duplicated samples."""
        nodes: list[GateNode | ExpertNode] = [*self.gates_, *self.experts_]
        return float(sum(n.model.bound for n in nodes if n.model is not None))

    @property
    def n_features_in_(self) -> int:
        return len(self.feature_names_)

    @property
    def is_fitted(self) -> bool:
        return self._fitted

    def settings(self) -> dict[str, Any]:
        """The constructor arguments, JSON-able."""
        return {
            "depth": self.depth, "thresholds": list(self.thresholds), "degree": self.degree,
            "max_iter": self.max_iter, "tol": self.tol, "prior": list(self.prior), "seed": self.seed,
            "support": list(self.support), "window_rel": self.window_rel,
            "window_floor_mmh": self.window_floor_mmh,
        }

    def __repr__(self) -> str:
        state = "fitted" if self._fitted else "unfitted"
        return (f"MixtureOfExperts(depth={self.depth}, thresholds={list(self.thresholds)}, degree={self.degree}, "
                f"{state})")

    # ------------------------------------------------------------------ training
    def fit(self, X: np.ndarray, y: np.ndarray, feature_names: Sequence[str] | None = None,
            progress: ProgressCallback | None = None) -> MixtureOfExperts:
        """Train all gates, then all experts.

        Args:
            X: (N, F) features, finite.
            y: (N,) rain rates, mm/h, finite and >= 0.
            feature_names: F names (default f0, f1, ...), stored with the model.
            progress: optional ``progress(done, total, message)`` after each node.
        Returns:
            self. (BLAS runs on one thread meanwhile, see ``_threads``.)
        """
        with single_blas_thread():
            return self._fit(X, y, feature_names, progress)

    def _fit(self, X: np.ndarray, y: np.ndarray, feature_names: Sequence[str] | None,
             progress: ProgressCallback | None) -> MixtureOfExperts:
        t0 = time.perf_counter()
        X = _as_matrix(X, "X")
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 1 or y.shape[0] != X.shape[0]:
            raise DataError(f"y has shape {y.shape}, expected ({X.shape[0]},) to match X {X.shape}")
        if X.shape[0] == 0:
            raise DataError("cannot train on an empty training split (0 samples)")
        if not np.all(np.isfinite(y)):
            raise DataError(f"y has a non-finite value (row {int(np.argmax(~np.isfinite(y)))})")
        if np.any(y < 0):
            raise DataError(f"y has a negative rain rate (row {int(np.argmax(y < 0))}: {y[y < 0][0]} mm/h)")
        F = X.shape[1]
        if feature_names is None:
            names = tuple(f"f{i}" for i in range(F))
        else:
            names = tuple(str(n) for n in feature_names)
            if len(names) != F:
                raise DataError(f"{len(names)} feature names for {F} feature columns")
        rng = np.random.default_rng(self.seed)
        total = self.n_gates + self.n_experts + 1
        done = 0
        a0, b0, c0, d0 = self.prior
        gates: list[GateNode] = []
        for k, (lo, hi) in enumerate(tree.gate_ranges(self.thresholds)):
            h = self.thresholds[k]
            node = GateNode(index=k, threshold=h, range=(lo, hi))
            mask = tree.in_range(y, lo, hi)
            Xk, labels = X[mask], (y[mask] >= h).astype(np.float64)
            node.n_samples = int(mask.sum())
            n_pos = int(labels.sum())
            n_neg = node.n_samples - n_pos
            if node.n_samples == 0:
                node.reason = "no training samples in its range"
            elif n_pos == 0 or n_neg == 0:
                node.reason = f"its range holds only samples {'above' if n_neg == 0 else 'below'} {h:g} mm/h"
            else:
                minority = np.flatnonzero(labels == (1.0 if n_pos < n_neg else 0.0))
                extra = rng.choice(minority, size=abs(n_pos - n_neg), replace=True)
                weights = 1.0 + np.bincount(extra, minlength=node.n_samples)
                node.n_balanced = int(weights.sum())
                node.basis = PolynomialBasis.fit(Xk, degree=self.degree, weights=weights)
                node.model = VBLogisticRegression.fit(node.basis.transform(Xk), labels, weights=weights,
                                                      prior=(a0, b0), tol=self.tol, max_iter=self.max_iter)
            gates.append(node)
            done += 1
            if progress is not None:
                progress(done, total, f"gate {k + 1}/{self.n_gates} (y >= {h:g} mm/h)")
        experts: list[ExpertNode] = []
        for m, (lo, hi) in enumerate(tree.expert_ranges(self.thresholds)):
            expert = ExpertNode(index=m, range=(float(lo), float(hi)))
            mask = tree.in_range(y, lo, hi)
            expert.n_samples = int(mask.sum())
            if expert.n_samples == 0:
                expert.reason = "no training samples in its range"
            else:
                expert.basis = PolynomialBasis.fit(X[mask], degree=self.degree)
                expert.model = VBLinearRegression.fit(expert.basis.transform(X[mask]), y[mask],
                                                      prior=(a0, b0, c0, d0),
                                                      tol=self.tol, max_iter=self.max_iter)
            experts.append(expert)
            done += 1
            if progress is not None:
                progress(done, total, f"expert {m + 1}/{self.n_experts} ({_fmt_range(lo, hi)} mm/h)")
        self._set_nodes(gates, experts, names)
        fit_s = time.perf_counter() - t0
        post = self.posterior(X)
        err = post.prediction - y
        self.training_metrics_ = {
            "n_train": int(X.shape[0]),
            "fit_seconds": fit_s,
            "train_rmse": float(np.sqrt(np.mean(err * err))),
            "train_mean_error_prob": float(np.mean(post.error_prob)),
            "gates": [_gate_metrics(g) for g in gates],
            "experts": [_expert_metrics(e) for e in experts],
            "outside_support": _outside_support(y, self.support),
        }
        if progress is not None:
            progress(total, total, "training metrics")
        return self

    @property
    def support_warning(self) -> str | None:
        """A one-line warning when training targets fell outside the support (None otherwise,
        and for models trained before the check existed)."""
        out = self.training_metrics_.get("outside_support") if self.training_metrics_ else None
        if not out or not (out["below"] or out["above"]):
            return None
        n = out["below"] + out["above"]
        lo, hi = out["support_mmh"]
        return (f"{n} of {out['n']} training targets ({100.0 * n / max(out['n'], 1):.1f} %) lie outside the "
                f"model's support {lo:g}-{hi:g} mm/h (targets span {out['target_min']:.1f}-{out['target_max']:.1f} "
                f"mm/h): the mixture cannot predict them; widen [model] support_mmh")

    # ------------------------------------------------------------------ inference
    def _check_fitted(self) -> None:
        if not self._fitted:
            raise ConfigError("the model is not trained: call fit() or load a model file first")

    def posterior(self, X: np.ndarray) -> MixturePosterior:
        """Full posterior for (N, F) features (vectorized; large N is processed in chunks)."""
        self._check_fitted()
        X = _as_matrix(X, "X")
        if X.shape[1] != self.n_features_in_:
            raise DataError(f"X has {X.shape[1]} feature columns, the model was trained on {self.n_features_in_} "
                            f"({', '.join(self.feature_names_)})")
        if X.shape[0] <= 1024:  # too small for BLAS threads anyway; skip the limiter's overhead
            return self._posterior(X)
        with single_blas_thread():
            return MixturePosterior.concatenate(
                [self._posterior(X[i : i + _CHUNK]) for i in range(0, X.shape[0], _CHUNK)])

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(prediction (N,) mm/h, error probability (N,))."""
        post = self.posterior(X)
        return post.prediction, post.error_prob

    def _folded(self) -> tuple[PolynomialBasis | None, np.ndarray, dict[tuple[str, int], slice]]:
        """Inference weights of all trained nodes in one matrix (cached).

        Returns (ref, W, cols): ``ref.raw(X) @ W[:, cols[node]]`` gives the node's
        [m^T phi | phi^T R] without building the node's own basis: the column scaling is folded
        into the weights (:meth:`PolynomialBasis.fold`) and the node's input scaling is
        re-expressed in ref's monomials (:meth:`PolynomialBasis.change_matrix`). So inference
        computes the monomials once and multiplies one matrix for the whole tree.
        """
        if self._folded_cache is None:
            trained = [(kind, n) for kind, nodes in (("gate", self.gates_), ("expert", self.experts_))
                       for n in nodes if n.trained]
            ref = trained[0][1].basis if trained else None
            blocks, cols, start = [], {}, 0
            for kind, node in trained:
                W = np.column_stack([node.model.mean, node.model.cov_factor])  # type: ignore[union-attr]
                block = node.basis.change_matrix(ref) @ node.basis.fold(W)  # type: ignore[union-attr, arg-type]  # trained nodes have a basis
                blocks.append(block)
                cols[(kind, node.index)] = slice(start, start + block.shape[1])
                start += block.shape[1]
            W_all = np.ascontiguousarray(np.concatenate(blocks, axis=1)) if blocks else np.zeros((1, 0))
            self._folded_cache = (ref, W_all, cols)
        return self._folded_cache

    def _set_nodes(self, gates: list[GateNode], experts: list[ExpertNode], names: tuple[str, ...]) -> None:
        """Install trained nodes (from fit or a model file)."""
        self.gates_, self.experts_, self.feature_names_ = gates, experts, names
        self._folded_cache = None
        self._fitted = True

    def _posterior(self, X: np.ndarray) -> MixturePosterior:
        N = X.shape[0]
        K, M = self.n_gates, self.n_experts
        expert_alive = self.expert_alive_
        mode, _ = tree.routing(self.depth, expert_alive)
        ref, W_all, cols = self._folded()
        big = ref.raw(X) @ W_all if ref is not None else np.zeros((N, 0))  # every node at once
        gate_probs = np.empty((N, K))
        for k, g in enumerate(self.gates_):
            if mode[k] == 0 and g.trained:
                out = big[:, cols[("gate", k)]]
                act, proj = out[:, 0], out[:, 1:]
                s2 = np.einsum("ij,ij->i", proj, proj)
                gate_probs[:, k] = expit(act / np.sqrt(1.0 + (math.pi / 8.0) * s2))
            else:
                gate_probs[:, k] = {0: 0.5, 1: 1.0, 2: 0.0, 3: 0.5}[int(mode[k])]
        weights = tree.leaf_weights(gate_probs, self.depth)
        weights[:, ~expert_alive] = 0.0
        weights /= weights.sum(axis=1, keepdims=True)
        means = np.zeros((N, M))
        stds = np.ones((N, M))
        for m, e in enumerate(self.experts_):
            if e.trained:
                out = big[:, cols[("expert", m)]]
                proj = out[:, 1:]
                means[:, m] = out[:, 0]
                stds[:, m] = np.sqrt(1.0 / e.model.noise_precision + np.einsum("ij,ij->i", proj, proj))  # type: ignore[union-attr]
        s = mixture.summarize(weights, means, stds, support=self.support, window_rel=self.window_rel,
                              window_floor=self.window_floor_mmh)
        return MixturePosterior(
            gate_probs=gate_probs, expert_weights=weights, expert_means=means, expert_stds=stds,
            prediction=s.prediction, error_prob=s.error_prob, window_lo=s.window_lo, window_hi=s.window_hi,
            mean=s.mean, std=s.std, candidates=s.candidates, candidate_mass=s.candidate_mass,
            candidate_valid=s.candidate_valid, support=self.support,
        )


def _as_matrix(X: Any, name: str) -> np.ndarray:
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{name} is not numeric") from None
    if X.ndim != 2:
        raise DataError(f"{name} must be a 2-D array (samples x features), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        row, col = np.argwhere(~np.isfinite(X))[0]
        raise DataError(f"{name} has a non-finite value (row {row}, column {col})")
    return X


def _outside_support(y: np.ndarray, support: tuple[float, float]) -> dict[str, Any]:
    """How many targets (mm/h) lie below / above the support, and their span."""
    lo, hi = support
    return {"n": int(y.size), "below": int(np.sum(y < lo)), "above": int(np.sum(y > hi)),
            "target_min": float(np.min(y)), "target_max": float(np.max(y)), "support_mmh": [float(lo), float(hi)]}


def _fmt_range(lo: float, hi: float) -> str:
    return f"{lo:g}..{'inf' if math.isinf(hi) else f'{hi:g}'}"


def _gate_metrics(g: GateNode) -> dict[str, Any]:
    out: dict[str, Any] = {"threshold": g.threshold,
                           "range": [g.range[0], None if math.isinf(g.range[1]) else g.range[1]],
                           "n_samples": g.n_samples, "n_balanced": g.n_balanced, "trained": g.trained,
                           "reason": g.reason}
    if g.model is not None:
        out.update(n_iter=g.model.n_iter, converged=g.model.converged, lower_bound=g.model.bound)
    return out


def _expert_metrics(e: ExpertNode) -> dict[str, Any]:
    out: dict[str, Any] = {"range": [e.range[0], None if math.isinf(e.range[1]) else e.range[1]],
                           "n_samples": e.n_samples, "trained": e.trained, "reason": e.reason}
    if e.model is not None:
        out.update(n_iter=e.model.n_iter, converged=e.model.converged, lower_bound=e.model.bound,
                   noise_std_mmh=float(1.0 / math.sqrt(e.model.noise_precision)))
    return out


def support_of(model: Any | None) -> tuple[float, float]:
    """(lo, hi) of the rain rates ``model`` puts probability on, mm/h; without a model (a view
    with none trained yet) the default support, :data:`rainfall_core.settings.SUPPORT_MMH`."""
    lo, hi = S.SUPPORT_MMH.default if model is None else model.support
    return float(lo), float(hi)
