"""Windowed statistics equal a naive recomputation; runs, groups and gaps are respected."""

from __future__ import annotations

import numpy as np
import pytest

from rainfall_core.errors import DataError
from rainfall_core.features import compute_windows, window_feature_names, window_features


def naive(values, t, target, J, S, starts):
    X = np.array([np.ravel(np.column_stack([values[s:s + J].mean(0), values[s:s + J].std(0)])) for s in starts])
    y = np.array([target[s:s + J].mean() for s in starts])
    tc = np.array([(t[s] + t[s + J - 1]) / 2 for s in starts])
    return X, y, tc


def test_names_follow_model_notes_order():
    assert window_feature_names(("count", "intensity", "range", "mst")) == (
        "mean_count", "std_count", "mean_intensity", "std_intensity", "mean_range", "std_range", "mean_mst", "std_mst")


@pytest.mark.parametrize("J,S", [(1, 1), (5, 1), (50, 10), (150, 10), (7, 3)])
def test_equal_to_naive_recomputation(rng, J, S):
    F = 600
    values = np.column_stack([rng.poisson(800, F), rng.uniform(5, 9, F), rng.uniform(3, 4, F), rng.normal(1, 0.05, F)])
    values = values.astype(float)
    t = 1.7e9 + 0.1 * np.arange(F)
    target = rng.uniform(10, 30, F)
    X, y, tc = window_features(values, t, target, frames_per_window=J, step_frames=S)
    starts = np.arange(0, F - J + 1, S)
    Xn, yn, tn = naive(values, t, target, J, S, starts)
    np.testing.assert_allclose(X, Xn, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(y, yn, rtol=1e-12)
    np.testing.assert_allclose(tc, tn, rtol=0, atol=1e-6)


def test_windows_never_span_invalid_frames_groups_or_gaps(rng):
    F = 200
    values = rng.normal(size=(F, 2))
    t = np.arange(F) * 0.1
    t[120:] += 5.0                      # a 5 s gap after frame 119
    target = np.full(F, 12.0)
    target[40:45] = np.nan              # no ground truth
    group = np.where(np.arange(F) < 80, 0, 1)
    w = compute_windows(values, t, target, frames_per_window=10, step_frames=5, group=group)
    runs = [(0, 40), (45, 80), (80, 120), (120, 200)]
    expect = [s for a, b in runs for s in range(a, b - 10 + 1, 5)]
    assert w.start.tolist() == expect
    Xn, _, _ = naive(values, t, target, 10, 5, expect)
    np.testing.assert_allclose(w.X, Xn, rtol=1e-9, atol=1e-12)
    assert w.group.tolist() == [group[s] for s in expect]


def test_too_short_and_bad_arguments():
    X, y, t = window_features(np.ones((5, 3)), np.arange(5.0), np.ones(5), frames_per_window=6, step_frames=1)
    assert X.shape == (0, 6) and y.shape == (0,)
    with pytest.raises(DataError, match="must be >= 1"):
        window_features(np.ones((5, 3)), np.arange(5.0), np.ones(5), frames_per_window=0, step_frames=1)
    with pytest.raises(DataError, match="disagree"):
        window_features(np.ones((5, 3)), np.arange(4.0), np.ones(5), frames_per_window=2, step_frames=1)


def test_constant_features_have_zero_std_not_nan():
    X, _, _ = window_features(np.full((30, 1), 1e6 + 0.1), np.arange(30.0), np.ones(30), frames_per_window=10,
                              step_frames=1)
    assert np.all(X[:, 1] == 0) and np.allclose(X[:, 0], 1e6 + 0.1)
