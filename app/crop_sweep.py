"""Crop tuning from evidence: a *crop sweep* retrains the model at several crop-box sizes and
reports, for each, the rain points per frame and the RMSE.

For every size the session's dataset is built with that crop box (the rest of the dataset
setting as the session has it; exclusion boxes and intensity range as the request overrides them,
else the session's), a model with the
active model's depth, thresholds and degree (the default tree when none is active) is trained
on it and registered (not activated, named ``crop <size> m``) so that it appears in the models
table beside the others, and a row is reported: crop box, rain points per frame (mean over the
dataset's windows of the window feature ``mean_count``, i.e. over the kept frames; per segment
set point too), training and validation windows, validation and training RMSE, the model id.

Sweeps run one at a time on their own thread (the features of a new size build in the state's
low-priority worker under ``rainfall serve``); the API answers 202 with the job and reports its
progress (``/api/crop-sweep/{id}``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.jobs import Job, JobRegistry
from app.progress import time_left_text
from rainfall_core import settings as S
from rainfall_core.errors import ConfigError, DataError

#: At most this many sizes in one sweep (each size obeys the crop box's rule, settings.CROP_SIZE_M).
MAX_SIZES = 8
DEFAULT_SIZES_M = (6.0, 8.0, 10.0, 12.0, 15.0, 20.0)


@dataclass(kw_only=True)
class CropSweepJob(Job):
    """A crop sweep; ``rows`` one dict per finished size."""

    session_id: str
    sizes_m: tuple[float, ...]
    #: gate overrides of the sweep (DatasetSettings keywords; empty: the session's gate)
    gate: dict[str, Any] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "session_id": self.session_id, "sizes_m": list(self.sizes_m),
                "gate": {k: [list(b) for b in v] if k == "exclude_boxes" else v for k, v in self.gate.items()},
                "status": self.status,
                "progress": round(self.progress, 4), "stage": self.stage, "error": self.error, "rows": self.rows,
                "created_s": self.created_s, "finished_s": self.finished_s}


class CropSweeps:
    """The crop sweeps of one inspector state (one runs at a time)."""

    def __init__(self, state: Any) -> None:
        self.state = state
        from app.state import UnknownIdError

        self._jobs: JobRegistry[CropSweepJob] = JobRegistry("c", "crop sweep", UnknownIdError)
        self._one_at_a_time = threading.Lock()

    def submit(self, session_id: str | None, sizes_m: list[float] | None = None, *,
               gate: dict[str, Any] | None = None) -> CropSweepJob:
        """Queue a sweep over ``sizes_m`` (default :data:`DEFAULT_SIZES_M`) with the gate overrides
        ``gate`` (``exclude_boxes``, ``intensity_min``, ``intensity_max``; None values: the
        session's); DataError naming the bound."""
        sid = session_id or (self.state.session_ids[0] if self.state.session_ids else None)
        if sid is None:
            raise DataError("session_id: a crop sweep needs a session (this service has none)")
        self.state.session(sid)
        sizes = tuple(sorted({float(s) for s in (sizes_m or DEFAULT_SIZES_M)}))
        if not 1 <= len(sizes) <= MAX_SIZES:
            raise DataError(f"sizes_m: give 1..{MAX_SIZES} crop-box sizes, got {len(sizes)}")
        bad = [s for s in sizes if not S.CROP_SIZE_M.ok(s)]
        if bad:
            raise DataError(f"sizes_m: crop-box sizes must be {S.CROP_SIZE_M.rule()} m, got {bad}")
        gate = {k: v for k, v in (gate or {}).items() if v is not None}  # what the sweep reports
        try:  # checked now (the session's resolver applies the settings home's rules), not in the thread
            self.state.request_settings(sid, **gate)
        except ConfigError as exc:
            raise DataError(str(exc)) from None
        job = self._jobs.add(lambda jid: CropSweepJob(id=jid, session_id=sid, sizes_m=sizes, gate=gate))
        threading.Thread(target=self._run, args=(job,), name=f"rainfall-crop-sweep-{job.id}", daemon=True).start()
        return job

    def job(self, job_id: str) -> CropSweepJob:
        return self._jobs.get(job_id)

    def jobs(self) -> list[CropSweepJob]:
        return self._jobs.all()

    def _run(self, job: CropSweepJob) -> None:
        from rainfall_core.model import ModelConfig

        def work() -> None:
            base = self.state.default_settings(job.session_id)
            active = self.state.model() if self.state.active_model_id else None
            # the paper's primary tree, or the active one's
            config = (ModelConfig.like(active.model, source="crop sweep") if active is not None
                      else ModelConfig(source="crop sweep"))
            t0, n = time.monotonic(), len(job.sizes_m)
            for k, size in enumerate(job.sizes_m):
                # each size's sizes and gate were checked on submit; its build checks the rest
                settings = base.with_overrides(crop_size_m=size, **job.gate)
                where = f"{size:g} m ({k + 1} of {n})"

                def report(fraction: float, stage: str, k: int = k, where: str = where) -> None:
                    # the sizes' share of the sweep, each size's features and fit inside it
                    done = max(job.progress, (k + min(1.0, fraction)) / n)
                    left = time_left_text(t0, done)
                    job.report(done, f"{where}: {stage}" + (f"; sweep{left}" if left else ""))

                report(0.0, "building features")
                entry = self.state.train(config, settings, name=f"crop {size:g} m", activate=False,
                                         progress=report)
                job.rows.append(_row(size, self.state.problem(settings), entry))
                job.report((k + 1) / n, job.stage)

        with self._one_at_a_time:
            job.run(work)


def _row(size_m: float, problem: Any, entry: Any) -> dict[str, Any]:
    """One sweep row: rain points per frame (overall and per set point), windows, RMSE, model id."""
    names = list(problem.feature_names)
    counts = np.concatenate([problem.X_train, problem.X_val])[:, names.index("mean_count")] \
        if "mean_count" in names else np.zeros(0)
    by_rate: dict[str, float] = {}
    if "mean_count" in names and problem.group_train is not None:
        col = problem.X_train[:, names.index("mean_count")]
        for g in np.unique(problem.group_train):
            sel = problem.group_train == g
            # keyed by the segment's set point: the median target of its training windows
            by_rate[f"{float(np.median(problem.y_train[sel])):.1f}"] = round(float(col[sel].mean()), 2)
    m = entry.metrics or {}

    def rmse(split: str) -> float | None:  # the metrics block of the one scoring schema (evaluation.score_split)
        v = (m.get(split) or {}).get("metrics") or {}
        return None if v.get("rmse") is None else float(v["rmse"])

    return {"crop_size_m": size_m, "points_per_frame": round(float(counts.mean()), 2) if counts.size else None,
            "points_per_frame_by_rate": dict(sorted(by_rate.items(), key=lambda kv: float(kv[0]))),
            "windows_train": int(len(problem.y_train)), "windows_val": int(len(problem.y_val)),
            "rmse_val_mmh": rmse("val"), "rmse_train_mmh": rmse("train"), "model_id": entry.id}
