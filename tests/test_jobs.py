"""app.jobs: one lifecycle and one registry for training, tuning and crop-sweep jobs."""

from __future__ import annotations

import pytest

from app.crop_sweep import CropSweepJob
from app.jobs import Job, JobRegistry
from app.state import TrainingJob, TuneJob, UnknownIdError
from rainfall_core.errors import DataError


def test_a_job_runs_to_done_or_failed_with_the_message() -> None:
    job = Job(id="x1")
    seen = []

    def work() -> None:
        job.report(0.4, "half")
        job.report(0.2, "back")
        seen.append((job.status, job.progress))

    job.run(work)
    assert seen == [("running", 0.4)]  # progress never goes back
    assert (job.status, job.stage, job.progress, job.error) == ("done", "done", 1.0, None) and job.finished_s

    def fails() -> None:
        raise DataError("crop_size_m: too big")

    bad = Job(id="x2")
    bad.run(fails)
    assert (bad.status, bad.stage, bad.error) == ("failed", "failed", "crop_size_m: too big")
    crash = Job(id="x3")
    crash.run(lambda: print([][1]))
    assert crash.status == "failed" and str(crash.error).startswith("IndexError: ")


def test_the_registry_numbers_its_jobs_and_names_an_unknown_id() -> None:
    reg: JobRegistry[Job] = JobRegistry("c", "crop sweep", UnknownIdError)
    a, b = reg.add(lambda i: Job(id=i)), reg.add(lambda i: Job(id=i))
    assert (a.id, b.id) == ("c1", "c2") and reg.get("c2") is b and reg.all() == [a, b]
    with pytest.raises(UnknownIdError, match="unknown crop sweep 'c9'"):
        reg.get("c9")


def test_every_job_kind_is_a_job() -> None:
    assert all(issubclass(k, Job) for k in (TrainingJob, TuneJob, CropSweepJob))
