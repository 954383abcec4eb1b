"""Planning an experiment: which regression problems and models its runs need (each built or
trained once), and the frame tables they read, computed up front in one process pool.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

from rainfall_core.experiments.config import ExperimentConfig, RunSpec
from rainfall_core.io.session import Session
from rainfall_core.problem import RegressionProblem
from rainfall_core.settings import DatasetSettings

__all__ = ["build_dataset", "dataset_config", "dataset_key", "frame_jobs", "plan", "prefetch_frames", "run_key"]


def dataset_config(session: Session, params: DatasetSettings):
    """The feature pipeline's DatasetConfig for ``params`` on ``session``."""
    from rainfall_core.dataset import DatasetConfig

    return DatasetConfig.from_settings(session, params)


def build_dataset(session: Session, params: DatasetSettings, *, progress: bool) -> RegressionProblem:
    """Regression problem of ``params`` (frame tables come from the pipeline's cache)."""
    from rainfall_core.pipeline import build_problem

    # The config selects the recordings of the run's platforms, so nothing needs filtering here.
    return build_problem(dataset_config(session, params), progress=progress)


def dataset_key(params: DatasetSettings, session: Session | None = None) -> tuple:
    """Key of a regression problem: with a session, platforms resolve to recording names, so
    "stationary only" on a session that has only stationary recordings shares "all data"."""
    if session is None:
        return params.features_key()
    recs = tuple(r.name for r in session.recordings if r.platform in params.platforms)
    return (round(params.duration_s, 6), round(params.crop_size_m, 6), round(params.step_s, 6), params.noise, recs,
            *params.gate_key())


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
