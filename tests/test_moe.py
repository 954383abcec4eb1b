"""The mixture-of-experts tree: thresholds, training sets, dead nodes, inference, regime data."""

from __future__ import annotations

import re

import numpy as np
import pytest

from rainfall_core.errors import ConfigError, DataError
from rainfall_core.model import MixtureOfExperts, default_thresholds, tree, validate_thresholds


def regime_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Features whose relation to the rain rate changes at 10, 20 and 40 mm/h.

    x0 (like a point count) grows with y with a different slope in each range (a kinked,
    monotone curve); x1 (like a mean intensity) shifts level from range to range. One polynomial
    in (x0, x1) cannot follow the kinks; one expert per range can.
    """
    y = np.concatenate([rng.uniform(0.5, 10, n // 3), rng.uniform(10, 80, n - n // 3)])
    knots = np.array([0.0, 10.0, 20.0, 40.0, 80.0])
    levels = np.array([0.0, 10.0, 12.0, 52.0, 56.0])  # slopes 1, 0.2, 2, 0.1
    x0 = np.interp(y, knots, levels) + rng.normal(0, 0.05, n)
    x1 = np.searchsorted(knots[1:-1], y, side="right") + rng.normal(0, 0.15, n)
    return np.column_stack([x0, x1]), y


def test_thresholds_validation_messages():
    assert validate_thresholds([20, 10, 40], 2) == (20.0, 10.0, 40.0)
    with pytest.raises(ConfigError, match="needs 3 thresholds"):
        validate_thresholds([20, 10], 2)
    with pytest.raises(ConfigError, match="positive"):
        validate_thresholds([20, -10, 40], 2)
    with pytest.raises(ConfigError, match="positive"):
        validate_thresholds([20, float("nan"), 40], 2)
    with pytest.raises(ConfigError, match=r"threshold 2 .* left subtree of threshold 1"):
        validate_thresholds([20, 30, 40], 2)
    with pytest.raises(ConfigError, match=r"threshold 3 .* right subtree of threshold 1"):
        validate_thresholds([20, 10, 15], 2)
    # deeper: threshold 5 (right child of 10) must lie in (10, 20)
    with pytest.raises(ConfigError, match=r"threshold 5 .* must lie in \(10, 20\)"):
        validate_thresholds([20, 10, 40, 5, 25, 30, 60], 3)
    with pytest.raises(ConfigError, match="2\\^D - 1"):
        tree.depth_for(4)
    with pytest.raises(ConfigError):
        MixtureOfExperts(2, [20, 30, 40])


def test_paper_thresholds_per_depth():
    assert default_thresholds(2) == (20.0, 10.0, 40.0)
    for d in range(5):
        assert len(default_thresholds(d)) == 2 ** d - 1
        validate_thresholds(default_thresholds(d), d)
    assert default_thresholds(3, "secondary")[0] == 112.7
    with pytest.raises(ConfigError, match="no thresholds for depth 2"):
        default_thresholds(2, "secondary")


def test_node_ranges():
    assert tree.gate_ranges((20.0, 10.0, 40.0)) == [(0.0, np.inf), (0.0, 20.0), (20.0, np.inf)]
    assert np.array_equal(tree.expert_ranges((20.0, 10.0, 40.0)),
                          [[0, 10], [10, 20], [20, 40], [40, np.inf]])


def test_gates_train_on_their_range_with_balanced_classes(rng):
    X, y = regime_data(rng, 400)
    model = MixtureOfExperts(2).fit(X, y)
    root, left, right = model.gates_
    assert root.n_samples == 400
    assert left.n_samples == int(np.sum(y < 20)) and right.n_samples == int(np.sum(y >= 20))
    for g in model.gates_:
        lo, hi = g.range
        inside = y[(y >= lo) & (y < hi)]
        n_pos = int(np.sum(inside >= g.threshold))
        assert g.n_balanced == 2 * max(n_pos, len(inside) - n_pos)
    assert [e.n_samples for e in model.experts_] == [int(np.sum((y >= a) & (y < b))) for a, b in model.expert_ranges_]


def test_posterior_shapes_weights_sum_to_one(rng):
    X, y = regime_data(rng, 400)
    model = MixtureOfExperts(2).fit(X, y)
    post = model.posterior(X)
    assert post.gate_probs.shape == (400, 3) and post.expert_weights.shape == (400, 4)
    assert np.allclose(post.expert_weights.sum(axis=1), 1.0)
    assert np.all((post.gate_probs >= 0) & (post.gate_probs <= 1))
    assert np.all((post.error_prob >= 0) & (post.error_prob <= 1))
    assert np.all(post.expert_stds > 0)
    grid = np.linspace(0, 100, 11)
    assert post.pdf(grid).shape == (400, 11) and post.component_pdfs(grid).shape == (400, 4, 11)
    pred, err = model.predict(X)
    assert np.array_equal(pred, post.prediction) and np.array_equal(err, post.error_prob)


def test_batch_equals_one_at_a_time(rng):
    X, y = regime_data(rng, 300)
    model = MixtureOfExperts(2).fit(X, y)
    Xt = regime_data(rng, 40)[0]
    batch = model.posterior(Xt)
    for i in range(len(Xt)):
        one = model.posterior(Xt[i : i + 1])
        for f in ("prediction", "error_prob", "mean", "std", "expert_weights", "expert_means", "gate_probs"):
            assert np.allclose(getattr(one, f)[0], getattr(batch, f)[i], rtol=1e-10, atol=1e-12), f


def test_depth_zero_is_a_single_expert(rng):
    X, y = regime_data(rng, 200)
    model = MixtureOfExperts(0).fit(X, y)
    post = model.posterior(X)
    assert model.thresholds == () and post.gate_probs.shape == (200, 0)
    assert np.all(post.expert_weights == 1.0)
    assert np.all(np.isfinite(post.prediction))


def test_untrainable_nodes_get_weight_zero_and_never_nan(rng):
    # All rain below 15 mm/h: gate 1 (>= 20) sees one class, gate 3 and experts 3, 4 see nothing.
    y = rng.uniform(0.5, 15, 200)
    X = np.column_stack([y + rng.normal(0, 0.3, 200), rng.normal(size=200)])
    model = MixtureOfExperts(2).fit(X, y)
    assert model.gate_alive_.tolist() == [False, True, False]
    assert model.expert_alive_.tolist() == [True, True, False, False]
    assert "only samples below 20" in model.gates_[0].reason
    Xt = np.vstack([X, [[500.0, -50.0], [-500.0, 50.0]]])  # far outside the training data too
    post = model.posterior(Xt)
    for name in ("gate_probs", "expert_weights", "expert_means", "expert_stds", "prediction", "error_prob",
                 "mean", "std"):
        assert np.all(np.isfinite(getattr(post, name))), name
    assert np.all(post.expert_weights[:, 2:] == 0.0)
    assert np.allclose(post.expert_weights.sum(axis=1), 1.0)
    assert np.all(post.gate_probs[:, 0] == 0.0)  # routes everything left
    # only one expert's range has data
    y1 = rng.uniform(0.5, 9, 50)
    one = MixtureOfExperts(2).fit(np.column_stack([y1, y1 ** 2]), y1)
    p1 = one.posterior(np.column_stack([y1, y1 ** 2]))
    assert one.expert_alive_.tolist() == [True, False, False, False]
    assert np.all(p1.expert_weights[:, 0] == 1.0) and np.all(np.isfinite(p1.error_prob))


def test_depth_two_beats_depth_zero_on_regime_changing_features(rng):
    X, y = regime_data(rng, 800)
    Xv, yv = regime_data(rng, 400)
    rmse = {}
    for depth in (0, 2):
        pred, _ = MixtureOfExperts(depth).fit(X, y).predict(Xv)
        rmse[depth] = float(np.sqrt(np.mean((pred - yv) ** 2)))
    assert rmse[2] < 0.5 * rmse[0], rmse


def test_training_is_seeded(rng):
    X, y = regime_data(rng, 200)
    a = MixtureOfExperts(2, seed=3).fit(X, y).posterior(X)
    b = MixtureOfExperts(2, seed=3).fit(X, y).posterior(X)
    c = MixtureOfExperts(2, seed=4).fit(X, y).posterior(X)
    assert np.array_equal(a.gate_probs, b.gate_probs)
    assert not np.array_equal(a.gate_probs, c.gate_probs)


def test_progress_callback_reports_every_node_and_can_abort(rng):
    X, y = regime_data(rng, 200)
    calls = []
    MixtureOfExperts(2).fit(X, y, progress=lambda d, t, m: calls.append((d, t, m)))
    assert [c[0] for c in calls] == list(range(1, 9)) and all(c[1] == 8 for c in calls)
    assert "gate 1/3" in calls[0][2] and "expert 4/4" in calls[6][2]

    class Stop(Exception):
        pass

    def stop(d, t, m):
        if d == 2:
            raise Stop

    model = MixtureOfExperts(2)
    with pytest.raises(Stop):
        model.fit(X, y, progress=stop)
    assert not model.is_fitted


def test_training_metrics(rng):
    X, y = regime_data(rng, 200)
    m = MixtureOfExperts(2).fit(X, y, feature_names=["a", "b"])
    tm = m.training_metrics_
    assert tm["n_train"] == 200 and tm["train_rmse"] > 0 and len(tm["gates"]) == 3 and len(tm["experts"]) == 4
    assert all(g["converged"] for g in tm["gates"])
    assert m.feature_names_ == ("a", "b")


@pytest.mark.parametrize("bad, match", [
    (lambda X, y: (X[:, :, None], y), "2-D"),
    (lambda X, y: (X, y[:-1]), "expected"),
    (lambda X, y: (np.where(np.arange(X.size).reshape(X.shape) == 5, np.nan, X), y), "non-finite"),
    (lambda X, y: (X, np.where(np.arange(y.size) == 3, np.inf, y)), "non-finite"),
    (lambda X, y: (X, y - 100.0), "negative rain rate"),
    (lambda X, y: (X[:0], y[:0]), "empty"),
])
def test_fit_rejects_bad_input(rng, bad, match):
    X, y = regime_data(rng, 40)
    with pytest.raises(DataError, match=match):
        MixtureOfExperts(1).fit(*bad(X, y))


def test_posterior_rejects_bad_input(rng):
    X, y = regime_data(rng, 100)
    with pytest.raises(ConfigError, match="not trained"):
        MixtureOfExperts(1).posterior(X)
    model = MixtureOfExperts(1).fit(X, y)
    with pytest.raises(DataError, match="3 feature columns, the model was trained on 2"):
        model.posterior(np.zeros((3, 3)))
    with pytest.raises(DataError, match="non-finite"):
        model.posterior(np.array([[np.nan, 1.0]]))
    with pytest.raises(DataError, match="feature names"):
        MixtureOfExperts(1).fit(X, y, feature_names=["a"])


@pytest.mark.parametrize("kwargs, match", [
    ({"depth": -1}, "depth"), ({"degree": 9}, "degree"), ({"max_iter": 0}, "max_iter"), ({"tol": 0.0}, "tol"),
    ({"prior": (1, 1, 1)}, "prior"), ({"support": (10, 5)}, "support"), ({"window_floor_mmh": 0.0}, "window_floor"),
    ({"seed": -1}, "seed"), ({"window_rel": "x"}, "window_rel"), ({"prior": "abcd"}, "prior"),
])
def test_bad_settings_are_rejected(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        MixtureOfExperts(**kwargs)


def test_inputs_far_outside_the_training_data_give_finite_bounded_output(rng):
    X, y = regime_data(rng, 200)
    model = MixtureOfExperts(2).fit(X, y)
    post = model.posterior(np.array([[1e6, -1e6], [-1e9, 1e9], [1e300, 0.0]]))
    for name in ("prediction", "error_prob", "mean", "std", "expert_weights"):
        assert np.all(np.isfinite(getattr(post, name))), name
    assert np.all((post.prediction >= 0) & (post.prediction <= 400))
    assert np.all(post.std <= 200.0) and np.all((post.mean >= 0) & (post.mean <= 400))
    assert len(model.posterior(np.zeros((0, 2)))) == 0


def test_the_constructor_checks_each_keyword_by_the_settings_home_rule():
    import inspect

    from rainfall_core import settings as S

    rules = MixtureOfExperts._parameter_constraints
    keywords = set(inspect.signature(MixtureOfExperts).parameters) - {"thresholds"}
    assert set(rules) == keywords  # every keyword has its rule, declared once
    for name, rule in rules.items():  # the default of each keyword is its setting's default
        assert inspect.signature(MixtureOfExperts).parameters[name].default == rule.default, name
    assert rules["max_iter"] is S.MAX_ITER and rules["prior"] is S.PRIOR and rules["support"] is S.SUPPORT_MMH
    with pytest.raises(ConfigError, match=re.escape(S.MAX_ITER.rule())):
        MixtureOfExperts(max_iter=10 ** 8)  # above the bound the CLI, API and TOML already refused
    with pytest.raises(ConfigError, match=re.escape(S.SUPPORT_MMH.rule())):
        MixtureOfExperts(support=(-1.0, 5.0))
    model = MixtureOfExperts(np.int64(1), degree=np.int64(1), seed=np.int64(3), prior=np.array([2.0, 1, 1, 1]))
    assert (model.depth, model.degree, model.seed, model.prior) == (1, 1, 3, (2.0, 1.0, 1.0, 1.0))
    assert type(model.depth) is int and type(model.prior[0]) is float
