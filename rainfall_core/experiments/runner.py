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

import datetime as _dt
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import OutputExistsError
from rainfall_core.evaluation import cutoff_key
from rainfall_core.experiments.config import ExperimentConfig, RunSpec
from rainfall_core.experiments.planning import build_dataset, dataset_key, frame_jobs, plan, prefetch_frames, run_key
from rainfall_core.experiments.timing import frame_feature_timing, inference_timing, session_feature_timing
from rainfall_core.experiments.training import RunOutcome, save_run_model, train_all
from rainfall_core.fileio import atomic_directory
from rainfall_core.io.session import Session, load_session
from rainfall_core.model.modelfile import MODEL_EXTENSION
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings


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


# ----------------------------------------------------------------------------------------- run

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
            save_run_model(model, run, models_dir / f"{run.run_id}{MODEL_EXTENSION}", session)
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


__all__ = ["run_experiment", "ensure_session", "plan", "frame_feature_timing", "inference_timing"]
