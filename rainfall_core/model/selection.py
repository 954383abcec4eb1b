"""Model selection (``rainfall tune``): tree depth, thresholds, basis degree and weight prior by
grouped cross-validation on the training split only.

The paper's fixed tree (depth 2, thresholds 20/10/40) suits its data; on data with few tight
clusters of windows per expert the quadratic experts extrapolate wildly. The
search here scores every candidate tree on folds of whole segments (:mod:`.crossval`):

- **candidates** (:func:`threshold_sets`): for every depth, the paper's presets and the
  ``[model.thresholds]`` of the config, thresholds at equal-count quantiles of the targets, and
  thresholds in the gaps between the segments' set points (so that no segment is cut between two
  experts), each with every basis degree, with the paper's weight prior; then the best few with
  the other weight priors; then a **refinement**: each threshold of the best tree of every depth
  moved to its neighbouring data-derived position (set-point gaps, else target deciles), rounds
  while some depth's best tree improves.
- **scores** of the pooled out-of-fold predictions: mean log predictive density ``lpd`` (the
  density the predicted mixture puts on the held-out target; higher is better), RMSE, MAE, RMSE
  and retention below 25 % error probability, and ``elbo``: the variational lower bound of the
  fitted nodes per training window (the evidence the paper, Sec. III, names for choosing model
  complexity from the training data alone), averaged over folds.
- candidates are ranked by one metric, ties by fewer basis terms. The default is the RMSE: the
  held-out log density rewards a broad mixture that hedges over the whole range as much as a
  sharp right one (on the demo session the best-``lpd`` tree had a CV RMSE of 5.0 mm/h where the
  best-RMSE tree had 3.2), while users judge rain estimates by their error. Fits run in
  a pool of processes (one BLAS thread each), seeded, bounded by a time budget: when it runs out
  no new candidate starts and the leaderboard holds what was scored.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from rainfall_core.config import Section
from rainfall_core.errors import ConfigError, DataError
from rainfall_core.model import tree
from rainfall_core.model.crossval import DEFAULT_FOLDS, Folds, make_folds
from rainfall_core.model.settings import ModelConfig
from rainfall_core.problem import RegressionProblem
from rainfall_core.workers import cap_workers, make_pool, stop_pool

#: Ranking metrics: name -> (key in a score row, True if higher is better).
METRICS: dict[str, tuple[str, bool]] = {
    "lpd": ("lpd", True), "rmse": ("rmse", False), "rmse25": ("rmse_25", False), "elbo": ("elbo", True),
}
#: Error-probability cutoff of the filtered scores (the paper's headline cutoff).
FILTER_CUTOFF = 0.25
#: The paper's weight prior (a0, b0, c0, d0) and a firmer one: E[alpha] = 10 with shape 10, so
#: weights of the standardized basis are pulled harder towards 0 (less extrapolation).
PRIOR_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "paper": (1.0, 1.0, 1.0, 1.0),
    "firm": (10.0, 1.0, 1.0, 1.0),
}


@dataclass(frozen=True)
class TuneSettings:
    """The search space and limits of :func:`tune` (``[tune]`` section of a TOML, CLI flags).

    Attributes:
        depths, degrees: tree depths and basis degrees to try.
        priors: weight priors (a0, b0, c0, d0) to try; the first is used in the first stage.
        folds: number of folds (fewer when there are fewer groups).
        metric: ranking metric, one of :data:`METRICS`.
        budget_s: wall-clock budget in seconds (None: no limit).
        max_candidates: cap on the candidates scored (all stages together).
        refine_top: how many depths (their best trees, best depth first) get their thresholds refined.
        workers: processes running fold fits (None: :func:`default_workers`, both cores here).
        seed: fold assignment seed (the model's own seed comes from the model config).
    """

    depths: tuple[int, ...] = (0, 1, 2, 3)
    degrees: tuple[int, ...] = (1, 2)
    priors: tuple[tuple[float, float, float, float], ...] = (PRIOR_PRESETS["paper"], PRIOR_PRESETS["firm"])
    folds: int = DEFAULT_FOLDS
    metric: str = "rmse"
    budget_s: float | None = None
    max_candidates: int = 40
    refine_top: int = 3
    workers: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        from rainfall_core.settings import DEGREE, DEPTH, MODEL_SEED

        if not self.depths or not all(DEPTH.ok(d) for d in self.depths):
            raise ConfigError(f"tune: every depth must be {DEPTH.rule()}, got {list(self.depths)}")
        if not self.degrees or not all(DEGREE.ok(d) for d in self.degrees):
            raise ConfigError(f"tune: every degree must be {DEGREE.rule()}, got {list(self.degrees)}")
        if not self.priors or any(len(p) != 4 or not all(math.isfinite(v) and v > 0 for v in p) for p in self.priors):
            raise ConfigError(f"tune: every prior must be four positive numbers (a0, b0, c0, d0), got {self.priors}")
        if self.metric not in METRICS:
            raise ConfigError(f"tune: metric must be one of {', '.join(METRICS)}, got '{self.metric}'")
        if self.folds < 2:
            raise ConfigError(f"tune: folds must be >= 2, got {self.folds}")
        if self.budget_s is not None and not self.budget_s > 0:
            raise ConfigError(f"tune: budget must be > 0 seconds, got {self.budget_s}")
        if self.max_candidates < 1:
            raise ConfigError(f"tune: max_candidates must be >= 1, got {self.max_candidates}")
        if self.workers is not None and self.workers < 1:
            raise ConfigError(f"tune: workers must be >= 1, got {self.workers}")
        if not MODEL_SEED.ok(self.seed):  # numpy's SeedSequence takes no negative seed
            raise ConfigError(f"tune: seed must be {MODEL_SEED.rule()}, got {self.seed}")


def parse_tune_section(section: Section, base: TuneSettings | None = None) -> TuneSettings:
    """Parse a ``[tune]`` table (keys as :class:`TuneSettings`, ``budget_s``; unknown keys rejected)."""
    d = base or TuneSettings()
    priors = d.priors
    sub = section.sub("priors")  # [tune.priors] name = [a0, b0, c0, d0], tried in file order
    if section.has("priors"):
        priors = tuple(sub.floats(name, positive=True) for name in list(sub.table))  # type: ignore[misc]
        sub.reject_unknown()
        if not priors:
            raise ConfigError(f"{sub.where}: give at least one prior, e.g. paper = [1.0, 1.0, 1.0, 1.0]")
    budget = section.float("budget_s", default=d.budget_s if d.budget_s is not None else 0.0, minimum=0.0)
    out = TuneSettings(
        depths=_ints(section, "depths", d.depths),
        degrees=_ints(section, "degrees", d.degrees),
        priors=priors,
        folds=section.int("folds", default=d.folds, minimum=2),
        metric=section.str("metric", default=d.metric, choices=tuple(METRICS)),
        budget_s=budget or None,
        max_candidates=section.int("max_candidates", default=d.max_candidates, minimum=1),
        refine_top=section.int("refine_top", default=d.refine_top, minimum=0),
        workers=d.workers, seed=section.int("seed", default=d.seed, minimum=0),
    )
    section.reject_unknown()
    return out


def _ints(section: Section, key: str, default: tuple[int, ...]) -> tuple[int, ...]:
    values = section.floats(key, default=default)
    if any(v != int(v) for v in values):
        raise ConfigError(f"{section.where}: '{key}' must be whole numbers, got {list(values)}")
    return tuple(int(v) for v in values)


@dataclass(frozen=True)
class Candidate:
    """One tree to score: depth, level-order thresholds (mm/h), basis degree, weight prior, and
    where its thresholds came from (``paper``, ``config``, ``quantiles``, ``set-point gaps``,
    ``refined``)."""

    thresholds: tuple[float, ...]
    degree: int
    prior: tuple[float, float, float, float]
    origin: str

    @property
    def depth(self) -> int:
        return tree.depth_for(len(self.thresholds))

    def describe(self) -> str:
        thr = ",".join(f"{h:g}" for h in self.thresholds) or "-"
        return f"depth {self.depth} [{thr}] degree {self.degree} prior {prior_name(self.prior)}"


def partition_key(c: Candidate, y: np.ndarray) -> tuple:
    """What decides the fitted tree: which expert range each training target falls in (two
    threshold sets with no target between them train identical nodes), degree and prior."""
    bins = np.searchsorted(np.sort(np.asarray(c.thresholds, dtype=np.float64)), y, side="right")
    return (c.depth, bins.astype(np.int8).tobytes(), c.degree, tuple(c.prior))


def prior_name(prior: Sequence[float]) -> str:
    for name, p in PRIOR_PRESETS.items():
        if tuple(float(v) for v in prior) == p:
            return name
    return "/".join(f"{v:g}" for v in prior)


# ----------------------------------------------------------------------------------- candidates

def set_points(y: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """Sorted median target of each group (the segments' set points), mm/h; () without groups."""
    if groups is None:
        return np.zeros(0)
    g = np.asarray(groups).astype(str)
    return np.sort(np.array([np.median(y[g == name]) for name in np.unique(g)]))


def training_targets(problem: RegressionProblem) -> dict[str, np.ndarray]:
    """Where a problem's targets lie, for choosing thresholds: ``train_mmh`` and ``val_mmh`` (sorted
    targets of each split, mm/h) and ``set_points_mmh`` (:func:`set_points` of the training split)."""
    return {"train_mmh": np.sort(problem.y_train), "val_mmh": np.sort(problem.y_val),
            "set_points_mmh": set_points(problem.y_train, problem.group_train)}


def gap_positions(y: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """Thresholds that cut no segment: midpoints between neighbouring set points whose segments'
    target ranges do not overlap (sorted, mm/h)."""
    if groups is None:
        return np.zeros(0)
    g = np.asarray(groups).astype(str)
    spans = sorted((float(np.median(y[g == n])), float(y[g == n].min()), float(y[g == n].max())) for n in np.unique(g))
    out = []
    hi_so_far = -math.inf
    for (_m0, _lo0, hi0), (_m1, lo1, _hi1) in zip(spans, spans[1:]):
        hi_so_far = max(hi_so_far, hi0)
        if lo1 > hi_so_far:  # a clean gap: everything below ends before everything above starts
            out.append(round(0.5 * (hi_so_far + lo1), 3))
    return np.asarray(out)


def _pick(positions: np.ndarray, y: np.ndarray, n: int) -> tuple[float, ...] | None:
    """n of ``positions`` nearest to the equal-count quantiles of y; None if fewer than n distinct."""
    if n == 0:
        return ()
    positions = np.unique(positions[positions > 0])
    if len(positions) < n:
        return None
    chosen: list[float] = []
    for q in np.arange(1, n + 1) / (n + 1):
        target = float(np.quantile(y, q))
        for p in positions[np.argsort(np.abs(positions - target), kind="stable")]:
            if p not in chosen:
                chosen.append(float(p))
                break
    return tuple(sorted(chosen)) if len(set(chosen)) == n else None


def threshold_sets(depth: int, y: np.ndarray, groups: np.ndarray | None, base: ModelConfig
                   ) -> list[tuple[str, tuple[float, ...]]]:
    """Candidate threshold sets (level order) for one depth, with their origin; deduplicated."""
    n = tree.n_gates(depth)
    if n == 0:
        return [("single expert", ())]
    found: list[tuple[str, tuple[float, ...]]] = []
    for preset in tree.PRESETS:
        if depth in tree.PRESETS[preset]:
            found.append((f"paper {preset}", tree.PRESETS[preset][depth]))
    if depth in base.thresholds:
        found.append(("config", base.thresholds[depth]))
    qs = np.quantile(y, np.arange(1, n + 1) / (n + 1))
    if len(np.unique(np.round(qs, 6))) == n and np.all(qs > 0):
        found.append(("quantiles", tuple(float(round(v, 3)) for v in qs)))
    gaps = _pick(gap_positions(y, groups), y, n)
    if gaps is not None:
        found.append(("set-point gaps", tuple(round(v, 3) for v in gaps)))
    out, seen = [], set()
    for origin, values in found:
        try:
            ordered = tree.level_order(values)
        except ConfigError:
            continue
        key = tuple(sorted(ordered))
        if key not in seen:
            seen.add(key)
            out.append((origin, ordered))
    return out


def refine_positions(y: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """Sorted positions a threshold may move to: set-point gaps, else target deciles."""
    gaps = gap_positions(y, groups)
    if len(gaps) >= 2:
        return gaps
    return np.unique(np.round(np.quantile(y, np.linspace(0.1, 0.9, 9)), 3))


def neighbours(c: Candidate, positions: np.ndarray) -> list[Candidate]:
    """Trees with one threshold of ``c`` moved to its next lower or higher position (order kept)."""
    s = sorted(c.thresholds)
    out = []
    for i, h in enumerate(s):
        lo = s[i - 1] if i > 0 else 0.0
        hi = s[i + 1] if i + 1 < len(s) else math.inf
        below = positions[(positions < h - 1e-9) & (positions > lo)]
        above = positions[(positions > h + 1e-9) & (positions < hi)]
        for new in ([below[-1]] if len(below) else []) + ([above[0]] if len(above) else []):
            moved = s.copy()
            moved[i] = float(new)
            out.append(replace(c, thresholds=tree.level_order(moved), origin="refined"))
    return out


# ------------------------------------------------------------------------------------- scoring

@dataclass
class Score:
    """Cross-validated scores of one candidate (None where not computed: failed or skipped)."""

    candidate: Candidate
    lpd: float | None = None
    rmse: float | None = None
    mae: float | None = None
    rmse_25: float | None = None
    retention_25: float | None = None
    elbo: float | None = None
    fit_s: float | None = None
    n_terms: int = 0
    stage: str = ""
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and self.lpd is not None

    def to_dict(self) -> dict[str, Any]:
        c = self.candidate
        return {"depth": c.depth, "thresholds": list(c.thresholds), "degree": c.degree, "prior": list(c.prior),
                "prior_name": prior_name(c.prior), "origin": c.origin, "stage": self.stage, "lpd": self.lpd,
                "rmse": self.rmse, "mae": self.mae, "rmse_25": self.rmse_25, "retention_25": self.retention_25,
                "elbo": self.elbo, "fit_s": self.fit_s, "n_terms": self.n_terms, "error": self.error}


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _score(c: Candidate, parts: list[dict[str, Any]], stage: str) -> Score:
    """Pool the out-of-fold results of one candidate into its scores."""
    parts = sorted(parts, key=lambda p: p["k"])  # fold order, not completion order: same sums
    y = np.concatenate([p["y"] for p in parts])
    pred = np.concatenate([p["pred"] for p in parts])
    err = np.concatenate([p["err"] for p in parts])
    logp = np.concatenate([p["logp"] for p in parts])
    keep = err < FILTER_CUTOFF
    d = y - pred
    return Score(
        candidate=c, lpd=_finite(float(np.mean(logp))), rmse=float(np.sqrt(np.mean(d * d))),
        mae=float(np.mean(np.abs(d))),
        rmse_25=float(np.sqrt(np.mean(d[keep] ** 2))) if np.any(keep) else None,
        retention_25=float(np.mean(keep)), elbo=float(np.mean([p["elbo"] for p in parts])),
        fit_s=float(np.mean([p["fit_s"] for p in parts])), n_terms=int(max(p["n_terms"] for p in parts)),
        stage=stage)


# Worker-process state: the training split and the folds (sent once per worker, not per task).
_DATA: dict[str, Any] = {}


def _init_worker(X: np.ndarray, y: np.ndarray, test: tuple[np.ndarray, ...], base: ModelConfig) -> None:
    _DATA.update(X=X, y=y, test=test, base=base)


def _fit_fold(c: Candidate, k: int) -> dict[str, Any]:
    """Fit ``c`` on all folds but ``k`` and predict fold ``k`` (runs in a worker, or in-process)."""
    X, y, test, base = _DATA["X"], _DATA["y"], _DATA["test"], _DATA["base"]
    mask = np.ones(len(y), dtype=bool)
    mask[test[k]] = False
    model = replace(base, degree=c.degree, prior=c.prior).build(thresholds=c.thresholds)
    t0 = time.perf_counter()
    model.fit(X[mask], y[mask])
    fit_s = time.perf_counter() - t0
    post = model.posterior(X[test[k]])
    n_terms = sum(n.basis.n_terms for n in (*model.gates_, *model.experts_) if n.basis is not None)
    return {"k": k, "y": y[test[k]], "pred": post.prediction, "err": post.error_prob,
            "logp": post.log_pdf(y[test[k]]), "elbo": model.lower_bound_ / int(mask.sum()), "fit_s": fit_s,
            "n_terms": n_terms}


class _Runner:
    """Scores candidates fold by fold, in a process pool or (one worker) in this process."""

    def __init__(self, problem: RegressionProblem, folds: Folds, base: ModelConfig, workers: int,
                 deadline: float | None, progress: Callable[[int, int, str], None] | None, total: int) -> None:
        self.folds, self.deadline, self.progress = folds, deadline, progress
        self.done_fits, self.total_fits = 0, total * folds.n_folds
        self.budget_hit = False
        self.started_any = False
        args = self._args = (problem.X_train, problem.y_train, folds.test, base)
        self.pool: ProcessPoolExecutor | None = None
        if workers > 1:
            # spawn: safe beside the web service's threads; each worker limits BLAS to one thread
            # itself (MixtureOfExperts.fit), so two workers use the two cores.
            self.pool = make_pool(workers, initializer=_init_worker, initargs=args)
        else:
            _init_worker(*args)
        self.workers = workers

    def close(self, *, abort: bool = False) -> None:
        """Shut the pool down; ``abort`` (an error or interrupt): at once, killing running fits."""
        if self.pool is not None:
            if abort:
                stop_pool(self.pool)
            else:
                self.pool.shutdown(wait=True, cancel_futures=True)

    def _out_of_time(self) -> bool:
        """Past the deadline (never before the first candidate started: a result always has one)."""
        if not self.started_any:
            self.started_any = True
            return False
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.budget_hit = True
        return self.budget_hit

    def _tick(self, message: str) -> None:
        self.done_fits += 1
        if self.progress is not None:
            self.total_fits = max(self.total_fits, self.done_fits)
            self.progress(self.done_fits, self.total_fits, message)

    def run(self, candidates: list[Candidate], stage: str) -> list[Score]:
        """Scores of ``candidates`` (those not started before the deadline are left out)."""
        K = self.folds.n_folds
        parts: dict[int, list] = {i: [] for i in range(len(candidates))}
        errors: dict[int, str] = {}
        started: set[int] = set()
        if self.pool is not None:
            try:
                self._run_pool(candidates, parts, errors, started)
            except BrokenProcessPool:
                # Worker processes could not start or died (e.g. a __main__ that spawn cannot
                # re-import): the same fits, in this process.
                warnings.warn("rainfall: tune worker processes failed; fitting in this process", RuntimeWarning,
                              stacklevel=2)
                self.pool.shutdown(wait=False, cancel_futures=True)
                self.pool, self.workers = None, 1
                _init_worker(*self._args)
                parts = {i: [] for i in range(len(candidates))}
                errors.clear()
                started.clear()
        if self.pool is None:
            for i, c in enumerate(candidates):
                if self._out_of_time():
                    break
                started.add(i)
                for k in range(K):
                    try:
                        parts[i].append(_fit_fold(c, k))
                    except Exception as exc:  # noqa: BLE001 - one bad candidate must not end the search
                        errors[i] = _message(exc)
                    self._tick(c.describe())
                    if i in errors:
                        break
        out = []
        for i in sorted(started):
            c = candidates[i]
            if i in errors:
                out.append(Score(candidate=c, stage=stage, error=errors[i]))
            elif len(parts[i]) == K:
                out.append(_score(c, parts[i], stage))
        return out

    def _run_pool(self, candidates, parts, errors, started) -> None:
        K = self.folds.n_folds
        queue = [(i, k) for i in range(len(candidates)) for k in range(K)]
        pending: dict[Future, tuple[int, int]] = {}
        pos = 0
        while pos < len(queue) or pending:
            # Keep two tasks per worker in flight; a new candidate starts only before the deadline
            # (its remaining folds are then always submitted, so started candidates complete).
            while pos < len(queue) and len(pending) < 2 * self.workers:
                i, k = queue[pos]
                if k == 0:
                    if self._out_of_time():
                        queue = queue[:pos]
                        break
                    started.add(i)
                pending[self.pool.submit(_fit_fold, candidates[i], k)] = (i, k)  # type: ignore[union-attr]
                pos += 1
            if not pending:
                break
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i, k = pending.pop(fut)
                try:
                    parts[i].append(fut.result())
                except BrokenProcessPool:
                    raise
                except Exception as exc:  # noqa: BLE001
                    errors.setdefault(i, _message(exc))
                self._tick(candidates[i].describe())


def _message(exc: BaseException) -> str:
    from rainfall_core.errors import RainfallError

    return str(exc) if isinstance(exc, RainfallError) else f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------------------- search

@dataclass
class TuneResult:
    """The leaderboard (best first) and how it was made."""

    rows: list[Score]
    metric: str
    folds: Folds
    elapsed_s: float
    budget_s: float | None
    budget_hit: bool
    workers: int
    settings: TuneSettings = field(repr=False, default_factory=TuneSettings)

    @property
    def best(self) -> Score:
        ok = [r for r in self.rows if r.ok]
        if not ok:
            errors = "; ".join(sorted({r.error or "not scored" for r in self.rows})) or "no candidate was scored"
            raise DataError(f"tune: no candidate could be scored ({errors})")
        return ok[0]

    def to_dict(self) -> dict[str, Any]:
        return {"metric": self.metric, "folds": self.folds.to_dict(), "elapsed_s": self.elapsed_s,
                "budget_s": self.budget_s, "budget_hit": self.budget_hit, "workers": self.workers,
                "n_candidates": len(self.rows), "leaderboard": [r.to_dict() for r in self.rows]}


def rank(rows: list[Score], metric: str) -> list[Score]:
    """Scored rows best first by ``metric`` (ties: fewer basis terms), then failed/unscored ones."""
    key, higher = METRICS[metric]

    def sort_key(r: Score):
        v = getattr(r, key)
        if not r.ok or v is None:
            return (1, 0.0, r.n_terms)
        return (0, -v if higher else v, r.n_terms)

    return sorted(rows, key=sort_key)


def best_per_depth(rows: list[Score], metric: str) -> dict[int, Score]:
    """The best scored tree of each depth >= 1, best depth first."""
    out: dict[int, Score] = {}
    for r in rank(rows, metric):
        if r.ok and r.candidate.depth > 0 and r.candidate.depth not in out:
            out[r.candidate.depth] = r
    return out


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def tune(problem: RegressionProblem, base: ModelConfig | None = None, settings: TuneSettings | None = None, *,
         progress: Callable[[int, int, str], None] | None = None) -> TuneResult:
    """Search trees by grouped cross-validation on ``problem``'s training split (module docstring).

    Args:
        problem: the regression problem (its validation split is never looked at).
        base: the model settings every candidate starts from (iterations, support, window, seed).
        settings: search space and limits.
        progress: ``progress(done_fits, total_fits, message)`` after each fold fit (may raise to abort).
    """
    base = base or ModelConfig()
    settings = settings or TuneSettings()
    t0 = time.monotonic()
    deadline = t0 + settings.budget_s if settings.budget_s is not None else None
    folds = make_folds(problem, settings.folds, seed=settings.seed)
    y = problem.y_train
    groups = folds.groups if folds.kind == "segments" else None
    first_prior = settings.priors[0]
    stage1 = [Candidate(thresholds=thr, degree=deg, prior=first_prior, origin=origin)
              for depth in sorted(set(settings.depths)) for origin, thr in threshold_sets(depth, y, groups, base)
              for deg in settings.degrees]
    # The single expert and the paper's presets first: they are scored even when the budget or
    # max_candidates cuts the first stage short.
    stage1.sort(key=lambda c: 0 if c.origin == "single expert" or c.origin.startswith("paper") else 1)
    stage1 = stage1[:settings.max_candidates]
    estimate = min(settings.max_candidates, len(stage1) + 3 * (len(settings.priors) - 1) + 8 * settings.refine_top)
    workers = cap_workers(settings.workers or default_workers())
    runner = _Runner(problem, folds, base, workers, deadline, progress, estimate)
    seen: set[tuple] = set()
    rows: list[Score] = []

    def run(cands: list[Candidate], stage: str) -> list[Score]:
        fresh = []
        for c in cands:
            key = partition_key(c, y)
            if key not in seen and len(seen) < settings.max_candidates:
                seen.add(key)
                fresh.append(c)
        scored = runner.run(fresh, stage) if fresh else []
        rows.extend(scored)
        return scored

    try:
        run(stage1, "structure")
        # Stage 2: the other weight priors for the three best trees.
        top = [r.candidate for r in rank(rows, settings.metric)[:3] if r.ok]
        run([replace(c, prior=p) for c in top for p in settings.priors[1:]], "prior")
        # Stage 3: move each threshold of the best tree of every depth to its neighbouring data
        # position; rounds while some depth's best tree improves.
        positions = refine_positions(y, groups)
        for _ in range(4):
            if runner.budget_hit or len(seen) >= settings.max_candidates:
                break
            before = best_per_depth(rows, settings.metric)
            moves = [n for r in list(before.values())[:settings.refine_top] for n in neighbours(r.candidate, positions)]
            if not run(moves, "refine") or best_per_depth(rows, settings.metric) == before:
                break
    except BaseException:
        runner.close(abort=True)
        raise
    runner.close()
    if progress is not None:
        progress(runner.done_fits, runner.done_fits, "done")
    return TuneResult(rows=rank(rows, settings.metric), metric=settings.metric, folds=folds,
                      elapsed_s=time.monotonic() - t0, budget_s=settings.budget_s, budget_hit=runner.budget_hit,
                      workers=workers, settings=settings)


def build_best(result: TuneResult, base: ModelConfig | None = None):
    """An untrained :class:`MixtureOfExperts` with the best candidate's settings."""
    c = result.best.candidate
    return replace(base or ModelConfig(), degree=c.degree, prior=c.prior).build(thresholds=c.thresholds)
