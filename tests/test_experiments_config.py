"""Experiment config parsing and validation: every bad input gets a message naming what is wrong."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import pytest

from rainfall_core.errors import ConfigError
from rainfall_core.experiments.config import (
    SessionLimits,
    check_runs,
    load_experiment_config,
)
from rainfall_core.experiments.runner import plan

THRESHOLDS = """
[model.thresholds]
depth_1 = [20.0]
depth_2 = [20.0, 10.0, 40.0]
depth_3 = [20.0, 10.0, 40.0, 5.0, 15.0, 30.0, 60.0]
"""

BASE = """
name = "t"
[session]
preset = "preset.toml"
seed = 3
[model]
depth = 2
""" + THRESHOLDS + """
[features]
duration_s = 10.0
crop_size_m = 10.0
"""

SWEEPS = """
[[sweeps]]
name = "depth"
parameter = "depth"
values = [0, 1, 2, 3]

[[sweeps]]
name = "duration"
parameter = "duration_s"
values = [5.0, 10.0, 15.0]

[[sweeps]]
name = "crop"
parameter = "crop_size_m"
values = [10.0, 15.0, 20.0]
platforms = ["stationary"]
"""


def write(tmp_path: Path, text: str, name: str = "exp.toml") -> Path:
    (tmp_path / "preset.toml").write_text("# stands in for a simulator preset\n")
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def load(tmp_path: Path, text: str):
    return load_experiment_config(write(tmp_path, text), check_session=False)


def limits(**kw) -> SessionLimits:
    args: dict[str, Any] = dict(platforms={"stationary": "stationary", "moving": "moving"},
                                usable_segment_s={"stationary": (400.0, 400.0), "moving": (100.0,)},
                                validation_s={"stationary": (20.0,), "moving": (20.0,)},
                                scene_extent_m=30.0, frame_rate_hz=10.0, source="<test session>")
    args.update(kw)
    return SessionLimits(**args)


def test_parses_sweeps_into_runs_with_static_parameters(tmp_path):
    cfg = load(tmp_path, BASE + SWEEPS)
    assert [s.name for s in cfg.sweeps] == ["depth", "duration", "crop"]
    depth = cfg.sweep("depth")
    assert [r.model.depth for r in depth.runs] == [0, 1, 2, 3]
    assert depth.runs[0].model.tree_thresholds == ()
    assert depth.runs[2].model.tree_thresholds == (20.0, 10.0, 40.0)
    assert all(r.dataset.duration_s == 10.0 and r.dataset.crop_size_m == 10.0 for r in depth.runs)
    crop = cfg.sweep("crop")
    assert [r.dataset.crop_size_m for r in crop.runs] == [10.0, 15.0, 20.0]
    assert all(r.dataset.platforms == ("stationary",) and r.model.depth == 2 for r in crop.runs)
    assert [r.label for r in cfg.sweep("duration").runs] == ["5 s", "10 s", "15 s"]
    assert depth.runs[0].label == "Depth 0 (single expert)"
    assert cfg.sweep("crop").static_description() == "Stationary data only, tree depth: 2, sampling duration: 10 s"
    assert depth.static_description() == "All data, sampling duration: 10 s, crop box: 10 m"


def test_plan_shares_features_and_identical_models(tmp_path):
    cfg = load(tmp_path, BASE + SWEEPS)
    feature_sets, trained_by = plan(cfg)
    # depth sweep and duration 10 s share all-data 10 s / 10 m; crop runs are stationary-only.
    assert len(feature_sets) == 1 + 2 + 3
    # depth-2 and duration-10-s are the same configuration: trained once, by the first.
    assert len(cfg.runs) == 10 and len(set(trained_by.values())) == 9
    dup = next(r for r in cfg.runs if r.run_id == "duration-10s")
    assert trained_by[dup.model_key()] == "depth-2"
    assert [r.run_id for r in cfg.sweep("crop").runs] == ["crop-10m", "crop-15m", "crop-20m"]


@pytest.mark.parametrize("extra, message", [
    ("[[sweeps]]\nname = \"x\"\nparameter = \"tree_size\"\nvalues = [1]\n", "unknown parameter 'tree_size'"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [1]\ncolour = 3\n", "unknown key(s) colour"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = []\n", "'values' must be a non-empty array"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [1, 1]\n", "duplicates"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [1.5]\n", "must be an integer"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [9]\n", "must be an integer >= 0 and <= 6"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"crop_size_m\"\nvalues = [-5.0]\n", "must be > 0"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"noise\"\nvalues = [\"magic\"]\n", "noise must be one of"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [1]\ndepth = 2\n", "'depth' is the swept parameter"),
    ("[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [1]\nplatforms = [\"boat\"]\n", "got 'boat'"),
])
def test_bad_sweeps_are_named(tmp_path, extra, message):
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, BASE + extra)
    assert message in str(exc.value)
    assert "exp.toml" in str(exc.value)


def test_depth_without_thresholds_names_the_table(tmp_path):
    text = BASE + "[[sweeps]]\nname = \"x\"\nparameter = \"depth\"\nvalues = [5]\n"  # no preset has depth 5
    with pytest.raises(ConfigError, match=r"\[model.thresholds\] depth_5"):
        load(tmp_path, text)


def test_thresholds_in_the_wrong_order_fail_at_load_time(tmp_path):
    # Before any simulation: the order is checked by the model configs' parser (one dialect).
    with pytest.raises(ConfigError, match="depth_2.*left subtree"):
        load(tmp_path, BASE.replace("depth_2 = [20.0, 10.0, 40.0]", "depth_2 = [10.0, 20.0, 40.0]") + SWEEPS)


def test_old_threshold_dialect_is_refused_with_a_hint(tmp_path):
    with pytest.raises(ConfigError, match=r"write depth_2 = \[\.\.\.\]"):
        load(tmp_path, BASE.replace("depth_2 = [20.0, 10.0, 40.0]", "2 = [20.0, 10.0, 40.0]") + SWEEPS)


@pytest.mark.parametrize("text, message", [
    (BASE.replace("depth = 2\n", "depth = 2\nlearning_rate = 0.1\n", 1) + SWEEPS, "unknown key(s) learning_rate"),
    (BASE + "speed = 3\n" + SWEEPS, "unknown key(s) speed"),
    (BASE.replace("duration_s = 10.0", "duration_s = \"long\"") + SWEEPS, "'duration_s' must be a number"),
    (BASE, "missing key 'sweeps'"),
    (BASE + SWEEPS + SWEEPS, "duplicate sweep names"),
    (BASE.replace("depth_2 = [20.0, 10.0, 40.0]", "depth_2 = [20.0, 10.0]") + SWEEPS, "depth 2 needs 3 thresholds"),
    (BASE + "[evaluation]\ncutoffs = [1.5]\n" + SWEEPS, "must be > 0 and <= 1"),
    (BASE + "[report]\nbaseline_sweep = \"nope\"\n" + SWEEPS, "unknown sweep 'nope'"),
    (BASE + "[report]\nbaseline_sweep = \"duration\"\nbaseline_value = 7.0\n" + SWEEPS,
     "'baseline_value' must be one of"),
])
def test_bad_keys_are_named(tmp_path, text, message):
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, text)
    assert message in str(exc.value)


@pytest.mark.parametrize("session, message", [
    ('[session]\ndir = "no/such/session"\n', "session directory 'no/such/session' not found"),
    ('[session]\npreset = "missing.toml"\nseed = 1\n', "simulator preset 'missing.toml' not found"),
    ('[session]\npreset = "preset.toml"\n', "needs a 'seed'"),
    ('[session]\ndir = "."\npreset = "preset.toml"\nseed = 1\n', "exactly one of 'dir'"),
    ('[session]\ndir = "."\n', "not a session directory"),
    ('[session]\nbag = "x"\n', "unknown key(s) bag"),
])
def test_bad_sessions_are_named(tmp_path, session, message):
    text = BASE.replace('[session]\npreset = "preset.toml"\nseed = 3\n', session) + SWEEPS
    with pytest.raises(ConfigError) as exc:
        load(tmp_path, text)
    assert message in str(exc.value)


def test_sweep_values_checked_against_the_session(tmp_path):
    cfg = load(tmp_path, BASE + SWEEPS)
    check_runs(cfg, limits())  # all buildable
    with pytest.raises(ConfigError, match=r"'crop'.*crop box of 20 m is larger than the scene \(18.0 m across"):
        check_runs(cfg, limits(scene_extent_m=18.0))
    with pytest.raises(ConfigError, match=r"'duration'.*duration_s = 15 s is longer than every usable segment"):
        check_runs(cfg, limits(usable_segment_s={"stationary": (12.0,), "moving": (12.0,)}))
    with pytest.raises(ConfigError, match=r"duration_s = 15 s is longer than every validation range"):
        check_runs(cfg, limits(validation_s={"stationary": (12.0,), "moving": (12.0,)}))
    with pytest.raises(ConfigError, match=r"'crop'.*no stationary recordings in the session"):
        check_runs(cfg, limits(platforms={"moving": "moving"}, usable_segment_s={"moving": (100.0,)},
                               validation_s={"moving": (20.0,)}))
    with pytest.raises(ConfigError, match=r"duration_s = 10 s is not a whole number of frames at 0.15 Hz \(at least 2"):
        check_runs(cfg, limits(frame_rate_hz=0.15))


PRESET_90S = """
[simulation]
name = "limits"
sensor = "vls128"
scene = "hall"
[disdrometer]
interval_s = 2.0
[output]
validation_s = 20.0
[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [15.0, 30.0, 50.0]
segment_duration_s = 90.0
"""


def test_preset_limits_come_from_the_simulator_preset(tmp_path):
    """With a real simulator preset (rain hall 72 x 48 m, 90 s segments, 2 s disdrometer) the
    checks run before anything is simulated."""
    (tmp_path / "p90.toml").write_text(PRESET_90S)

    def cfg(sweep):
        p = tmp_path / "demo.toml"
        p.write_text('name = "d"\n[session]\npreset = "p90.toml"\nseed = 1\n'
                     f'cache_dir = "{tmp_path / "cache"}"\n' + sweep)
        return p
    ok = load_experiment_config(cfg('[[sweeps]]\nname = "c"\nparameter = "crop_size_m"\nvalues = [10.0, 20.0]\n'))
    assert ok.limits.scene_extent_m == 48.0 and ok.limits.trim_s == 20.0
    assert ok.limits.usable_segment_s["stationary"] == (50.0, 50.0, 50.0)
    with pytest.raises(ConfigError, match=r"crop box of 50 m is larger than the scene \(48.0 m across, preset"):
        load_experiment_config(cfg('[[sweeps]]\nname = "c"\nparameter = "crop_size_m"\nvalues = [10.0, 50.0]\n'))
    with pytest.raises(ConfigError, match=r"duration_s = 60 s is longer than every usable segment \(longest 50 s "
                                          r"after trimming 20 s"):
        load_experiment_config(cfg('[[sweeps]]\nname = "t"\nparameter = "duration_s"\nvalues = [10.0, 60.0]\n'))
    assert not (tmp_path / "cache").exists()  # nothing simulated


def test_model_support_is_parsed_with_the_model_configs_rule(tmp_path):
    cfg = load(tmp_path, BASE.replace("depth = 2\n", "depth = 2\nsupport_mmh = [0.0, 800.0]\n", 1) + SWEEPS)
    assert all(r.model.support_mmh == (0.0, 800.0) for r in cfg.runs)
    assert load(tmp_path, BASE + SWEEPS).runs[0].model.support_mmh == (0.0, 400.0)
    with pytest.raises(ConfigError, match="support_mmh"):
        load(tmp_path, BASE.replace("depth = 2\n", "depth = 2\nsupport_mmh = [50.0, 10.0]\n", 1) + SWEEPS)
