"""The inspector's timeline is computed by the core with the problem files' code: for the same
settings its windows inside the kept ground truth are exactly the problem file's rows."""

from __future__ import annotations

import numpy as np
import pytest

from rainfall_core.dataset import DatasetConfig
from rainfall_core.io.session import load_session
from rainfall_core.pipeline import build_problem, frame_table
from rainfall_core.timeline import disdrometer_trace, recording_timeline


@pytest.fixture(scope="module")
def cfg(sim_session_dir) -> DatasetConfig:
    return DatasetConfig.from_session(load_session(sim_session_dir), duration_s=5.0, step_s=1.0)


def test_timeline_windows_equal_the_problem_rows(cfg: DatasetConfig) -> None:
    problem = build_problem(cfg, progress=False, workers=1)
    table = frame_table(cfg.session, "stationary", cfg, workers=1)
    tl = recording_timeline(cfg, table)
    kept = tl.group >= 0
    # Every problem row, training and validation, is one kept timeline window (same order).
    X = np.vstack([problem.X_train, problem.X_val])
    y = np.concatenate([problem.y_train, problem.y_val])
    t = np.concatenate([problem.t_train, problem.t_val])
    order = np.argsort(t, kind="stable")
    assert kept.sum() == len(y)
    np.testing.assert_array_equal(tl.window_t_s[kept], t[order])
    np.testing.assert_allclose(tl.X[kept], X[order], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tl.target_mmh[kept], y[order], rtol=0, atol=1e-12)
    # The split of each kept window is the problem's (group % 2: 1 = validation).
    assert problem.t_val is not None
    val = np.isin(tl.window_t_s, problem.t_val)
    np.testing.assert_array_equal(tl.group[kept] % 2 == 1, val[kept])
    # Outside the kept ground truth the timeline still has windows, without a target.
    assert (~kept).any()
    assert np.isnan(tl.target_mmh[~kept]).all()


def test_no_timeline_window_spans_a_segment_or_split_edge(cfg: DatasetConfig) -> None:
    table = frame_table(cfg.session, "stationary", cfg, workers=1)
    tl = recording_timeline(cfg, table)
    group = table.segment * 2 + table.split
    J = cfg.frames_per_window
    first = np.searchsorted(table.t_s, tl.window_end_s) - (J - 1)
    for s in first:
        assert len(set(group[s:s + J].tolist())) == 1


def test_timeline_trace_is_the_filtered_ground_truth(cfg: DatasetConfig) -> None:
    rec = cfg.session.recording("stationary")
    trace = disdrometer_trace(cfg.session, rec)
    assert trace.t_s.shape == trace.raw_mmh.shape == trace.filtered_mmh.shape
    # Trimmed readings (10 at each segment end) are NaN; the others are close to the raw log.
    assert np.isnan(trace.filtered_mmh).any() and np.isfinite(trace.filtered_mmh).any()
    tl = recording_timeline(cfg, frame_table(cfg.session, rec, cfg, workers=1), trace=trace)
    assert tl.trace.t_s[0] >= tl.frame_t_s[0] - 60.0 and tl.trace.t_s[-1] <= tl.frame_t_s[-1] + 60.0
