"""Run an experiment: session -> shared features -> models -> evaluation -> results, with progress.

Work is shared wherever two runs need the same thing:

- a simulated session is written once into ``cache_dir`` (keyed by preset text and seed) and
  re-used by later experiments;
- the feature pipeline caches per-frame feature tables per recording, crop box and noise mode,
  so the sampling-duration sweep computes each frame once;
- runs with the same dataset parameters share one regression problem (built once in memory);
- runs with identical dataset and model parameters (e.g. depth 2 / 10 s / 10 m appears in the
  depth and the duration sweeps) are trained once; the copy records ``same_as``.

Outputs are written into a temporary folder beside ``out_dir`` and renamed at the end, so an
interrupted run leaves nothing half-written.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import OutputExistsError
from rainfall_core.evaluation import cutoff_key
from rainfall_core.experiments.config import ExperimentConfig, RunSpec
from rainfall_core.experiments.timing import frame_feature_timing, inference_timing, session_feature_timing
from rainfall_core.fileio import atomic_directory
from rainfall_core.io.session import Session, load_session
from rainfall_core.model.modelfile import MODEL_EXTENSION
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings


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
            "calibration": self.calibration, "model_summary": self.model_summary,
            "timing": self.timing, "samples": self.samples,
        }


class Progress:
    """Stage messages and bars on stderr (tqdm), or nothing when disabled."""

    def __init__(self, enabled: bool, total_stages: int) -> None:
        self.enabled = enabled
        self.total = total_stages
        self.done = 0
        self.t0 = time.perf_counter()

    def stage(self, text: str) -> None:
        self.done += 1
        if self.enabled:
            from tqdm import tqdm

            tqdm.write(f"[{self.done}/{self.total}] {text}  (elapsed {time.perf_counter() - self.t0:.0f} s)",
                       file=sys.stderr)

    def note(self, text: str) -> None:
        if self.enabled:
            from tqdm import tqdm

            tqdm.write(f"      {text}", file=sys.stderr)


# ------------------------------------------------------------------------------------ session

def ensure_session(cfg: ExperimentConfig, *, progress: bool = True) -> tuple[Session, dict[str, Any]]:
    """The experiment's session: the user's directory, or the preset simulated once into the cache.

    Returns the session and a description (simulated or not, seconds spent simulating).
    """
    spec = cfg.session
    if spec.preset is None:
        assert spec.dir is not None  # a SessionSpec has exactly one of them
        return load_session(spec.dir), {"simulated": False, "dir": str(spec.dir), "simulate_s": 0.0}
    from rainfall_core.simulation.cache import simulated_session

    t0 = time.perf_counter()
    target, reused = simulated_session(spec.preset, spec.seed, cache_dir=spec.cache_dir, progress=progress)
    info: dict[str, Any] = {"simulated": True, "preset": str(spec.preset), "seed": spec.seed, "dir": str(target),
                            "reused": reused, "simulate_s": 0.0 if reused else time.perf_counter() - t0}
    return load_session(target), info


# ----------------------------------------------------------------------------------- features

def dataset_config(session: Session, params: DatasetSettings):
    """The feature pipeline's DatasetConfig for ``params`` on ``session``."""
    from rainfall_core.pipeline import DatasetConfig

    return DatasetConfig.from_settings(session, params)


def build_dataset(session: Session, params: DatasetSettings, *, progress: bool) -> RegressionProblem:
    """Regression problem of ``params`` (frame tables come from the pipeline's cache)."""
    from rainfall_core.pipeline import build_problem

    # The config selects the recordings of the run's platforms, so nothing needs filtering here.
    return build_problem(dataset_config(session, params), progress=progress)


# ----------------------------------------------------------------------------------- training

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


# ----------------------------------------------------------------------------------------- run

def dataset_key(params: DatasetSettings, session: Session | None = None) -> tuple:
    """Key of a regression problem: with a session, platforms resolve to recording names, so
    "stationary only" on a session that has only stationary recordings shares "all data"."""
    if session is None:
        return params.features_key()
    recs = tuple(r.name for r in session.recordings if r.platform in params.platforms)
    return (round(params.duration_s, 6), round(params.crop_size_m, 6), round(params.step_s, 6), params.noise, recs)


def run_key(run: RunSpec, session: Session | None = None) -> tuple:
    """Runs with equal keys give identical results (training is seeded): train once."""
    return (dataset_key(run.dataset, session), run.model.key())


def plan(cfg: ExperimentConfig, session: Session | None = None) -> tuple[list[tuple], dict[tuple, str]]:
    """Distinct feature sets (in first-use order) and, per model key, the run that trains it."""
    feature_keys: list[tuple] = []
    trained_by: dict[tuple, str] = {}
    for run in cfg.runs:
        fk = dataset_key(run.dataset, session)
        if fk not in feature_keys:
            feature_keys.append(fk)
        trained_by.setdefault(run_key(run, session), run.run_id)
    return feature_keys, trained_by


def frame_jobs(cfg: ExperimentConfig, session: Session) -> list[tuple[str, DatasetSettings]]:
    """Distinct (recording, dataset params) whose frame tables the runs need, largest first.

    Frame tables depend on the recording, crop box and noise mode only (not on the sampling
    duration), so one job per such combination covers every run.
    """
    seen: dict[tuple, tuple[str, DatasetSettings]] = {}
    for run in cfg.runs:
        d = run.dataset
        for rec in session.recordings:
            if rec.platform in d.platforms:
                seen.setdefault((rec.name, round(d.crop_size_m, 6), d.noise), (rec.name, d))
    length = {r.name: sum(s.duration_s for s in session.segments_of(r.name)) for r in session.recordings}
    # Longest-first keeps both cores busy to the end (bigger boxes hold more points per frame).
    return sorted(seen.values(), key=lambda j: -(length[j[0]] * j[1].crop_size_m ** 2))


def _frame_job(session: Session, recording: str, params: DatasetSettings, progress: bool = False) -> dict[str, Any]:
    """Worker: fill the pipeline's frame-table cache for one recording; summary only (small).

    With ``progress`` the pipeline's per-frame bar of this recording is shown (on stderr).
    """
    from rainfall_core.pipeline import problem_frame_features

    t0 = time.perf_counter()
    # Only the frames the problems use (in the ground truth's kept ranges), as build_problem does.
    arrays, hit = problem_frame_features(dataset_config(session, params), recording, progress=progress)
    n = arrays["n_points"]
    return {"recording": recording, "crop_size_m": params.crop_size_m, "noise": params.noise,
            "frames": int(len(n)), "seconds": time.perf_counter() - t0, "cached": hit,
            "mean_points": float(np.mean(n)) if len(n) else 0.0, "max_points": int(np.max(n)) if len(n) else 0}


def prefetch_frames(cfg: ExperimentConfig, session: Session, *, workers: int | None = None,
                    progress: bool = True) -> list[dict[str, Any]]:
    """Compute every needed frame table once, in parallel over (recording, crop box) jobs.

    The pipeline parallelises over the recordings of one build; the crop-box sweep builds
    stationary-only problems (one recording each), which would leave a core idle. Running all
    jobs of the experiment in one pool keeps both cores busy. Cached tables return at once.
    """
    jobs = frame_jobs(cfg, session)
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="frame features (recording x crop box)", unit="table", file=sys.stderr)
    out: list[dict[str, Any]] = []
    try:
        if n_workers == 1:
            for rec, params in jobs:
                out.append(_frame_job(session, rec, params, progress))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(_job_text(out[-1]))
        else:
            from concurrent.futures import as_completed

            from rainfall_core.workers import process_pool

            with process_pool(n_workers) as pool:
                # Each worker shows its recording's per-frame bar; this bar counts finished tables.
                futures = [pool.submit(_frame_job, session, rec, params, progress) for rec, params in jobs]
                for fut in as_completed(futures):
                    out.append(fut.result())
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix_str(_job_text(out[-1]))
    finally:
        if bar is not None:
            bar.close()
    return out


def _job_text(j: dict[str, Any]) -> str:
    return f"{j['recording']} {j['crop_size_m']:g} m: {j['frames']} frames in {j['seconds']:.0f} s"


def run_experiment(cfg: ExperimentConfig, out_dir: str | os.PathLike[str], *, progress: bool = True,
                   force: bool = False, png: bool = False) -> dict[str, Any]:
    """Run every sweep of ``cfg`` and write results.json, table.md and figures into ``out_dir``.

    Args:
        cfg: a validated config (:func:`~rainfall_core.experiments.config.load_experiment_config`).
        out_dir: output folder; must not exist (or be empty) unless ``force``.
        progress: stage messages and bars on stderr.
        force: replace an existing ``out_dir``.
        png: also write PNG next to each HTML figure (headless chromium; skipped if absent).
    Returns:
        The results dictionary that was written as results.json.
    """
    from rainfall_core.experiments import figures, report

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not force:
        raise OutputExistsError(f"{out}: folder exists and is not empty (use --force to replace it)")
    with atomic_directory(out, replace=force) as tmp:
        results = _run(cfg, tmp, progress=progress)
        report.write_results(results, tmp)
        fig_info = figures.write_figures(results, tmp / "figures", png=png)
        results["figures"] = fig_info
        report.write_results(results, tmp)  # again, now listing the figures
    return results


def _run(cfg: ExperimentConfig, out: Path, *, progress: bool) -> dict[str, Any]:
    t_start = time.perf_counter()
    feature_keys, _ = plan(cfg)
    prog = Progress(progress, 2 + len(feature_keys) + 1 + 1)

    preset = cfg.session.preset
    prog.stage("session: " + (f"simulating {preset.name} (seed {cfg.session.seed})"
                              if preset is not None else f"loading {cfg.session.dir}"))
    session, session_info = ensure_session(cfg, progress=progress)
    if session_info.get("simulated"):
        prog.note(("re-used cached session " if session_info["reused"] else
                   f"simulated in {session_info['simulate_s']:.0f} s into ") + session_info["dir"])
    feature_keys, trained_by = plan(cfg, session)
    prog.total = 2 + len(feature_keys) + 1 + 1

    prog.stage(f"frame features: {len(frame_jobs(cfg, session))} (recording, crop box) tables")
    t0 = time.perf_counter()
    frame_timing = prefetch_frames(cfg, session, progress=progress)
    prefetch_s = time.perf_counter() - t0
    prog.note(f"frame tables ready in {prefetch_s:.0f} s")

    problems: dict[tuple, RegressionProblem] = {}
    feature_timing: list[dict[str, Any]] = []
    first_params: dict[tuple, DatasetSettings] = {}
    for run in cfg.runs:
        first_params.setdefault(dataset_key(run.dataset, session), run.dataset)
    for fk in feature_keys:
        params = first_params[fk]
        prog.stage(f"windows: {params.duration_s:g} s, {params.crop_size_m:g} m box, "
                   f"{'+'.join(params.platforms)}")
        t0 = time.perf_counter()
        problems[fk] = build_dataset(session, params, progress=progress)
        dt = time.perf_counter() - t0
        p = problems[fk]
        feature_timing.append({"dataset": asdict(params), "seconds": dt, "n_train": int(len(p.y_train)),
                               "n_val": int(len(p.y_val))})
        prog.note(f"{len(p.y_train)} training and {len(p.y_val)} validation windows in {dt:.1f} s")
        if len(p.y_val) == 0:
            prog.note("warning: no validation windows for this configuration")

    # One training per distinct (problem, model) key; duplicates copy the first one's outcome.
    first_run: dict[tuple, RunSpec] = {}
    for run in cfg.runs:
        first_run.setdefault(run_key(run, session), run)
    jobs = [(run, problems[dataset_key(run.dataset, session)]) for run in first_run.values()]
    prog.stage(f"training and evaluating {len(jobs)} models")
    trained = train_all(jobs, cutoffs=cfg.cutoffs, bins=cfg.calibration_bins, progress=progress,
                        note=prog.note)
    models_dir = out / "models"
    outcomes: dict[str, RunOutcome] = {}
    models: dict[str, Any] = {}
    for run in cfg.runs:
        first = first_run[run_key(run, session)]
        outcome, model = trained[first.run_id]
        if first is run:
            _save_model(model, run, models_dir / f"{run.run_id}{MODEL_EXTENSION}")
            outcomes[run.run_id] = outcome
            models[run.run_id] = model
        else:
            outcomes[run.run_id] = RunOutcome(**{**outcome.__dict__, "spec": run, "same_as": first.run_id})

    prog.stage("timing measurements")
    timing = _timing(cfg, models, problems, feature_timing, frame_timing, session_info)
    timing["frame_tables"] = frame_timing
    timing["frame_tables_wall_s"] = prefetch_s
    timing["total_s"] = time.perf_counter() - t_start
    prog.note(f"total {timing['total_s']:.0f} s")

    from rainfall_core.experiments.report import PAPER_TABLE, RESULTS_FORMAT, RESULTS_VERSION

    return {
        "format": RESULTS_FORMAT, "version": RESULTS_VERSION,
        "name": cfg.name, "title": cfg.title, "config": str(cfg.path),
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "session": {**session_info, "name": session.name, "sensor": session.sensor,
                    "recordings": [{"name": r.name, "platform": r.platform} for r in session.recordings]},
        "cutoffs": list(cfg.cutoffs),
        "paper_reference": cfg.paper_reference,
        "baseline": _baseline(cfg, outcomes),
        "sweeps": [{"name": s.name, "title": s.title, "parameter": s.parameter, "values": list(s.values),
                    "static": s.static_description(), "runs": [r.run_id for r in s.runs]} for s in cfg.sweeps],
        "runs": {rid: o.to_json() for rid, o in outcomes.items()},
        "timing": timing,
        "paper": PAPER_TABLE,
    }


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
    for split in ("train", "val"):
        X, y = problem.split(split)
        if len(y):
            post = model.posterior(X)
            pred, err = post.prediction, post.error_prob
            pits[split] = pit_values(y, post.expert_weights, post.expert_means, post.expert_stds,
                                     support=model.support)
        else:
            pred, err = np.zeros(0), np.zeros(0)
            pits[split] = np.zeros(0)
        preds[split] = (y, np.asarray(pred, float), np.asarray(err, float))
    predict_s = time.perf_counter() - t0
    scores = {split: score_split(*preds[split], pits[split], cutoffs=cutoffs, bins=bins, window_rel=model.window_rel,
                                 window_floor_mmh=model.window_floor_mmh, support=model.support) for split in preds}
    samples = {}
    for split, (y, pred, err) in preds.items():
        t = problem.t_train if split == "train" else problem.t_val
        src = problem.source_train if split == "train" else problem.source_val
        samples[split] = {"y": _list(y, 4), "pred": _list(pred, 4), "err": _list(err, 5),
                          "t": _list(t, 2) if t is not None else None,
                          "source": [str(s) for s in src] if src is not None else None}
    outcome = RunOutcome(
        spec=run, same_as=None, n_train=int(len(problem.y_train)), n_val=int(len(problem.y_val)),
        metrics={split: scores[split]["metrics"] for split in preds},
        retention={split: scores[split]["retention"] for split in preds},
        calibration={split: scores[split]["calibration"] for split in preds},
        samples=samples,
        timing={"train_s": train_s, "predict_s": predict_s},
        model_summary=_model_summary(model),
    )
    return outcome, model


def _model_summary(model) -> dict[str, Any]:
    out: dict[str, Any] = {"depth": int(getattr(model, "depth", 0))}
    for attr in ("thresholds_", "expert_ranges_", "gate_alive_", "expert_alive_", "training_metrics_"):
        if hasattr(model, attr):
            out[attr.rstrip("_")] = _jsonable(getattr(model, attr))
    out["support_warning"] = getattr(model, "support_warning", None)
    return out


def _save_model(model, run: RunSpec, path: Path) -> None:
    from rainfall_core.model import save_model

    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, path, extra={"experiment_run": run.run_id, "dataset": asdict(run.dataset)})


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


def _baseline(cfg: ExperimentConfig, outcomes: dict[str, RunOutcome]) -> str | None:
    """Run shown in the uncertainty-filter figure: the configured one, else the best below 25 %."""
    if cfg.baseline_sweep is not None:
        from rainfall_core.experiments.config import _same

        for run in cfg.sweep(cfg.baseline_sweep).runs:
            if _same(run.value, cfg.baseline_value):
                return run.run_id
    best, best_rmse = None, float("inf")
    first_cut = cutoff_key(cfg.cutoffs[0])
    for rid, o in outcomes.items():
        r = o.metrics["train"]["cutoffs"][first_cut]["rmse"]
        if r is not None and r < best_rmse:
            best, best_rmse = rid, r
    return best


def _timing(cfg: ExperimentConfig, models: dict[str, Any], problems: dict[tuple, RegressionProblem],
            feature_timing: list[dict[str, Any]], frame_timing: list[dict[str, Any]],
            session_info: dict[str, Any]) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    first = cfg.runs[0].dataset
    out: dict[str, Any] = {"simulate_s": session_info.get("simulate_s", 0.0), "feature_builds": feature_timing}
    out["frame_features"] = frame_feature_timing(first.crop_size_m, cfg.timing_points,
                                                 repeats=cfg.timing_repeats, rng=rng)
    # Inference: the model of the baseline depth-2 style run (first trained run as fallback).
    rid = next(iter(models))
    for cand in models:
        if models[cand].depth == 2:
            rid = cand
            break
    model = models[rid]
    problem = next(p for p in problems.values()
                   if p.n_features == len(getattr(model, "feature_names_", p.feature_names)))
    out["inference"] = {"run_id": rid, **inference_timing(model, problem.X_train)}
    out["session_features"] = session_feature_timing(frame_timing, first)
    return out


# ------------------------------------------------------------------------------------ helpers

def _f(v: Any) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


def _list(a: Any, digits: int | None = None) -> list:
    arr = np.asarray(a, dtype=float).reshape(-1)
    if digits is not None:
        arr = np.round(arr, digits)
    return [float(v) if np.isfinite(v) else None for v in arr]


def _jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, dataclasses, named tuples and NaN to JSON-able values."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _f(obj)
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "biuf":
            return _jsonable(obj.tolist())
        return [str(v) for v in obj.reshape(-1)]
    if hasattr(obj, "_asdict"):
        return _jsonable(obj._asdict())
    if hasattr(obj, "__dataclass_fields__"):
        return _jsonable({k: getattr(obj, k) for k in obj.__dataclass_fields__})
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    with contextlib.suppress(TypeError, ValueError):
        return _f(obj)
    return str(obj)


__all__ = ["run_experiment", "ensure_session", "plan", "frame_feature_timing", "inference_timing"]
