"""Training and scoring the runs of an experiment: one model per distinct run, in worker processes
(one per core), each scored on both splits in the one schema of :func:`rainfall_core.evaluation.score_split`.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.evaluation import cutoff_key
from rainfall_core.experiments.config import RunSpec
from rainfall_core.jsonable import finite_list, jsonable
from rainfall_core.problem import RegressionProblem

__all__ = ["RunOutcome", "save_run_model", "train_all", "train_model"]


@dataclass
class RunOutcome:
    """Everything measured for one run (JSON-able through :meth:`to_json`)."""

    spec: RunSpec
    same_as: str | None
    n_train: int
    n_val: int
    metrics: dict[str, Any]
    retention: dict[str, Any]
    calibration: dict[str, Any]
    samples: dict[str, dict[str, list | None]]
    timing: dict[str, float]
    model_summary: dict[str, Any]
    #: per split, the scores against the true rate (simulated sessions) and the target's own
    #: error (``evaluation.reference_scores``); empty when the problem knows neither.
    truth: dict[str, Any] = field(default_factory=dict)
    reference: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        s = self.spec
        return {
            "run_id": s.run_id, "sweep": s.sweep, "parameter": s.parameter, "value": s.value,
            "label": s.label, "same_as": self.same_as,
            "model": {**{k: v for k, v in asdict(s.model).items() if k not in ("thresholds", "source")},
                      "thresholds": list(s.model.tree_thresholds)},
            "dataset": asdict(s.dataset),
            "n_train": self.n_train, "n_val": self.n_val,
            "metrics": self.metrics, "retention": self.retention,
            "calibration": self.calibration, "truth": self.truth, "reference": self.reference,
            "model_summary": self.model_summary,
            "timing": self.timing, "samples": self.samples,
        }


def train_model(spec: RunSpec, problem: RegressionProblem, *, progress: bool):
    """Fit the run's mixture of experts on the training split."""

    model = spec.model.build()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc=f"train {spec.run_id}", unit="node", file=sys.stderr, leave=False)
    try:
        model.fit(problem.X_train, problem.y_train, feature_names=list(problem.feature_names),
                  progress=_fit_callback(bar) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    return model


def _fit_callback(bar) -> Callable[..., None]:
    """Adapter from the model's progress callback to a tqdm bar (tolerant of its arguments)."""
    def cb(*args: Any, **kwargs: Any) -> None:
        done = kwargs.get("done", args[0] if args and isinstance(args[0], int) else None)
        total = kwargs.get("total", args[1] if len(args) > 1 and isinstance(args[1], int) else None)
        if total is not None and bar.total != total:
            bar.total = total
        if done is not None:
            bar.n = done
            bar.refresh()
        else:
            bar.update(1)
    return cb


def _train_job(run: RunSpec, problem: RegressionProblem, cutoffs: tuple[float, ...],
               bins: int) -> tuple[RunOutcome, Any]:
    """Worker: train and evaluate one run (no progress bar: several run at once)."""
    return _train_and_evaluate(run, problem, cutoffs=cutoffs, bins=bins, progress=False)


def train_all(jobs: list[tuple[RunSpec, RegressionProblem]], *, cutoffs: tuple[float, ...], bins: int,
              progress: bool, note: Callable[[str], None], workers: int | None = None
              ) -> dict[str, tuple[RunOutcome, Any]]:
    """Train and evaluate every job, one process per core (models are independent).

    BLAS runs on one thread per worker (the pool's rule, :mod:`rainfall_core.workers`) so that two
    workers do not fight over two cores.
    Returns ``{run_id: (outcome, fitted model)}``.
    """
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    out: dict[str, tuple[RunOutcome, Any]] = {}
    if n_workers == 1:
        for run, problem in jobs:
            note(f"model {run.run_id}: depth {run.model.depth}, {run.dataset.duration_s:g} s, "
                 f"{run.dataset.crop_size_m:g} m")
            out[run.run_id] = _train_and_evaluate(run, problem, cutoffs=cutoffs, bins=bins, progress=progress)
            note(f"{run.run_id}: " + _summary_line(out[run.run_id][0], cutoffs))
        return out
    from concurrent.futures import as_completed

    from rainfall_core.workers import process_pool

    # Deeper trees and bigger problems first, so that the last job to finish is a short one.
    order = sorted(jobs, key=lambda j: -(2 ** j[0].model.depth) * len(j[1].y_train))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order), desc="models", unit="model", file=sys.stderr)
    try:
        with process_pool(n_workers) as pool:  # its workers run BLAS on one thread (workers.py)
            futures = {pool.submit(_train_job, run, problem, cutoffs, bins): run for run, problem in order}
            for fut in as_completed(futures):
                run = futures[fut]
                out[run.run_id] = fut.result()
                msg = f"{run.run_id}: " + _summary_line(out[run.run_id][0], cutoffs)
                if bar is not None:
                    bar.update(1)
                    bar.write(f"      {msg}", file=sys.stderr)
    finally:
        if bar is not None:
            bar.close()
    return out


def _train_and_evaluate(run: RunSpec, problem: RegressionProblem, *, cutoffs: tuple[float, ...], bins: int,
                        progress: bool) -> tuple[RunOutcome, Any]:
    from rainfall_core.evaluation import pit_values, score_split

    t0 = time.perf_counter()
    model = train_model(run, problem, progress=progress)
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    preds = {}
    pits = {}
    log_density = {}
    for split in ("train", "val"):
        X, y = problem.split(split)
        if len(y):
            post = model.posterior(X)
            pred, err = post.prediction, post.error_prob
            pits[split] = pit_values(y, post.expert_weights, post.expert_means, post.expert_stds,
                                     support=model.support)
            log_density[split] = post.log_pdf(y)
        else:
            pred, err = np.zeros(0), np.zeros(0)
            pits[split] = log_density[split] = np.zeros(0)
        preds[split] = (y, np.asarray(pred, float), np.asarray(err, float))
    predict_s = time.perf_counter() - t0
    scores = {split: score_split(*preds[split], pits[split], cutoffs=cutoffs, bins=bins, window_rel=model.window_rel,
                                 window_floor_mmh=model.window_floor_mmh, support=model.support,
                                 log_density=log_density[split], truth=getattr(problem, f"truth_{split}"),
                                 target_noise=getattr(problem, f"target_noise_{split}"))
              for split in preds}
    samples = {}
    for split, (y, pred, err) in preds.items():
        t = problem.t_train if split == "train" else problem.t_val
        src = problem.source_train if split == "train" else problem.source_val
        truth = getattr(problem, f"truth_{split}")
        samples[split] = {"y": finite_list(y, 4), "pred": finite_list(pred, 4), "err": finite_list(err, 5),
                          "truth": finite_list(truth, 4) if truth is not None else None,
                          "t": finite_list(t, 2) if t is not None else None,
                          "source": [str(s) for s in src] if src is not None else None}
    outcome = RunOutcome(
        spec=run, same_as=None, n_train=int(len(problem.y_train)), n_val=int(len(problem.y_val)),
        metrics={split: scores[split]["metrics"] for split in preds},
        retention={split: scores[split]["retention"] for split in preds},
        calibration={split: scores[split]["calibration"] for split in preds},
        truth={split: scores[split]["truth"] for split in preds if "truth" in scores[split]},
        reference={split: scores[split]["reference"] for split in preds if "reference" in scores[split]},
        samples=samples,
        timing={"train_s": train_s, "predict_s": predict_s},
        model_summary=_model_summary(model),
    )
    return outcome, model


def _model_summary(model) -> dict[str, Any]:
    out: dict[str, Any] = {"depth": int(getattr(model, "depth", 0))}
    for attr in ("thresholds_", "expert_ranges_", "gate_alive_", "expert_alive_", "training_metrics_"):
        if hasattr(model, attr):
            out[attr.rstrip("_")] = jsonable(getattr(model, attr))
    out["support_warning"] = getattr(model, "support_warning", None)
    return out


def save_run_model(model, run: RunSpec, path: Path, session: Any = None) -> None:
    """Write a run's model with its dataset settings and, given the ``session``, the complete
    dataset record of its features (:func:`rainfall_core.model_match.dataset_record`)."""
    from rainfall_core.model import save_model

    dataset: dict[str, Any] = asdict(run.dataset)
    if session is not None:
        from rainfall_core.experiments.planning import dataset_config
        from rainfall_core.model_match import dataset_record

        dataset.update(dataset_record(dataset_config(session, run.dataset), getattr(model, "feature_names_", None)))
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, path, extra={"experiment_run": run.run_id, "dataset": dataset})


def _summary_line(o: RunOutcome, cutoffs: tuple[float, ...]) -> str:
    def fmt(split: str) -> str:
        m = o.metrics[split]
        if not m["n"]:
            return f"{split}: no samples"
        parts = [f"{split} RMSE {m['rmse']:.2f}"]
        for c in cutoffs:
            cell = m["cutoffs"][cutoff_key(c)]
            r = "-" if cell["rmse"] is None else f"{cell['rmse']:.2f}"
            parts.append(f"<{c:.0%} {r} ({cell['retention']:.1%})")
        return " ".join(parts)
    line = f"{fmt('train')}; {fmt('val')}; trained in {o.timing['train_s']:.1f} s"
    warning = o.model_summary.get("support_warning")
    return f"{line}\n  warning: {warning}" if warning else line
