"""The sensor study (``kind = "sensors"``): a model trained on one simulated sensor is scored on
its own validation split and on every window of another sensor; pooled training; config errors
name the key; the shipped study configs are valid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from rainfall_core.errors import ConfigError
from rainfall_core.experiments.sensor_study import is_sensor_study, load_sensor_study, run_sensor_study

TINY = """
[simulation]
name = "tiny-{sensor}"
sensor = "{sensor}"
scene = "hall"
seed = 4
start_time_s = 1772582400.0
transition_s = 0.0
gap_s = 0.0
[sensor]
return_mode = "strongest"
[rain]
fluctuation_rel = 0.02
local_fluctuation_rel = 0.0
[disdrometer]
interval_s = 0.5
counting_noise = false
[output]
raw_cloud = "none"
validation_s = 4.0
[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [8.0, 30.0]
segment_duration_s = 24.0
"""

STUDY = """
name = "tiny-sensors"
kind = "sensors"
[[sessions]]
name = "VLP-32C"
preset = "vlp32c.toml"
seed = 2
[[sessions]]
name = "OS1-64"
preset = "os1.toml"
seed = 2
[model]
depth = 1
[model.thresholds]
depth_1 = [15.0]
[features]
duration_s = 1.0
crop_size_m = 10.0
step_s = 0.5
[feature_sets]
geometry = ["count", "range", "mst"]
[[runs]]
train = "VLP-32C"
evaluate = ["VLP-32C", "OS1-64"]
[[runs]]
train = ["VLP-32C", "OS1-64"]
evaluate = ["OS1-64"]
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    (root / "vlp32c.toml").write_text(TINY.format(sensor="vlp32c"))
    (root / "os1.toml").write_text(TINY.format(sensor="os1-64"))
    (root / "study.toml").write_text(STUDY)
    return root


def test_sensor_study_trains_on_one_sensor_and_scores_the_other(study, tmp_path):
    cfg = load_sensor_study(study / "study.toml", cache_dir=tmp_path / "sessions")
    assert is_sensor_study(study / "study.toml") and [s.name for s in cfg.sessions] == ["VLP-32C", "OS1-64"]
    out = tmp_path / "out"
    res = run_sensor_study(cfg, out, progress=False)
    assert json.loads((out / "results.json").read_text())["runs"] == json.loads(json.dumps(res["runs"]))
    first, pooled = res["runs"]
    assert first["train"] == ["VLP-32C"] and pooled["n_train"] > first["n_train"]
    own, other = first["evaluations"]["VLP-32C"], first["evaluations"]["OS1-64"]
    assert own["seen_in_training"] and "all" not in own
    assert not other["seen_in_training"]
    n_other = other["train"]["metrics"]["n"] + other["val"]["metrics"]["n"]
    assert other["all"]["metrics"]["n"] == n_other > 0 and other["all"]["metrics"]["rmse"] >= 0
    assert "bias" in other["all"]["metrics"]
    assert res["sessions"]["OS1-64"]["sensor"] == "os1-64" and res["sessions"]["VLP-32C"]["sensor"] == "vlp32c"
    table = (out / "table.md").read_text()
    assert "| VLP-32C | geometry | OS1-64 | all |" in table
    assert "| VLP-32C + OS1-64 | geometry | OS1-64 | val |" in table


def test_sensor_study_config_errors(study, tmp_path):
    bad = {"session '?x'": STUDY.replace('evaluate = ["OS1-64"]', 'evaluate = ["x"]'),
           "appears twice": STUDY.replace('name = "OS1-64"', 'name = "VLP-32C"'),
           "unknown key(s) colour": STUDY + "colour = 1\n",
           "not found": STUDY.replace("os1.toml", "missing.toml"),
           "unknown per-frame feature": STUDY.replace('geometry = ["count"', 'geometry = ["counts"')}
    for words, text in bad.items():
        p = study / "bad.toml"
        p.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_sensor_study(p, cache_dir=tmp_path)
        msg = str(exc.value).replace("'x'", "'?x'")
        assert str(p) in msg and (words in msg or words.split()[-1] in msg), (words, msg)


@pytest.mark.parametrize("name", ["experiments_sensor_transfer.toml", "experiments_per_sensor.toml"])
def test_shipped_study_configs_check(name, capsys, tmp_path):
    path = Path(__file__).resolve().parents[1] / "sample_configs" / name
    assert main(["experiment", str(path), "--out", str(tmp_path / "o"), "--check"]) == 0
    assert "sensor study, 2 session(s)" in capsys.readouterr().err
