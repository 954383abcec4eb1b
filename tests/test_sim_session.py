"""Simulated sessions on disk: manifest, bags read back through the feature pipeline, disdrometer
log against the schedule, bit-for-bit reproducibility, bag formats, bad input and the CLI."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from rainfall_core.errors import ConfigError, OutputExistsError
from rainfall_core.io.bags import iter_clouds, read_float_topic, read_poses
from rainfall_core.io.disdrometer import read_disdrometer_csv
from rainfall_core.io.session import load_session
from rainfall_core.simulation import (
    TOPIC_DISDROMETER,
    TOPIC_NOISE,
    TOPIC_ODOM,
    TOPIC_RAW,
    load_preset,
    plan_session,
    simulate_session,
)
from rainfall_core.simulation.disdrometer import drop_flux
from rainfall_core.simulation.schedule import RateSchedule

PRESET = """
[simulation]
name = "tiny"
sensor = "{sensor}"
scene = "hall"
seed = 5
start_time_s = 1772582400.0
transition_s = 1.0
gap_s = 5.0

[rain]
fluctuation_rel = 0.03
fluctuation_time_s = 5.0
local_fluctuation_rel = 0.02
local_fluctuation_time_s = 2.0

[disdrometer]
interval_s = 0.5
accuracy_rel = 0.05
sampling_area_cm2 = 1080.0
{disdro_extra}

[output]
raw_cloud = "{raw}"
raw_decimation = 16
validation_s = 1.0

[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [15.0, 50.0]
segment_duration_s = {dur}
{extra}
"""

MOVING = """
[[recordings]]
name = "moving"
platform = "moving"
rates_mmh = [30.0]
segment_duration_s = 2.0
settle_s = 3.0
speed_mps = 3.0
"""


def write_preset(tmp_path: Path, *, sensor: str = "vls128", raw: str = "cropped", dur: float = 3.0,
                 extra: str = MOVING, disdro_extra: str = "", name: str = "p.toml") -> Path:
    p = tmp_path / name
    p.write_text(PRESET.format(sensor=sensor, raw=raw, dur=dur, extra=extra, disdro_extra=disdro_extra),
                 encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("simsession")
    out = tmp / "session"
    simulate_session(load_preset(write_preset(tmp)), out, progress=False)
    return out


def test_manifest_lists_topics_segments_and_validation(session_dir: Path) -> None:
    s = load_session(session_dir)
    assert s.sensor == "vls128" and s.frame_rate_hz == 10.0
    assert s.topics.cloud == TOPIC_RAW and s.topics.noise == TOPIC_NOISE
    assert s.topics.odometry == TOPIC_ODOM and s.topics.disdrometer == TOPIC_DISDROMETER
    assert s.feature_defaults == {"noise": "none"}
    assert [r.name for r in s.recordings] == ["stationary", "moving"]
    assert [r.platform for r in s.recordings] == ["stationary", "moving"]
    assert [seg.nominal_rate_mmh for seg in s.segments] == [15.0, 50.0, 30.0]
    assert [seg.name for seg in s.segments] == ["stationary-15", "stationary-50", "moving-30"]
    # Validation: 1 s from the middle of every constant-rate segment.
    for seg, val in zip(s.segments, s.validation):
        assert val.recording == seg.recording and val.duration_s == pytest.approx(1.0)
        assert 0.5 * (val.start_s + val.end_s) == pytest.approx(0.5 * (seg.start_s + seg.end_s))
    # The moving recording starts after the gap and 3 s of unrecorded settling.
    assert s.segments[2].start_s == pytest.approx(s.segments[1].end_s + 5.0 + 3.0)


def test_bags_hold_every_frame_on_every_topic(session_dir: Path) -> None:
    s = load_session(session_dir)
    rec = s.recording("stationary")
    noise = list(iter_clouds(rec.bag, TOPIC_NOISE))
    raw = list(iter_clouds(rec.bag, TOPIC_RAW))
    assert len(noise) == len(raw) == 60
    np.testing.assert_allclose(np.diff([f.t_s for f in noise]), 0.1, atol=1e-6)
    assert noise[0].t_s == pytest.approx(s.segments[0].start_s)
    for fn, fr in zip(noise, raw):
        assert set(np.unique(fn.points["label"]).tolist()) <= {1}
        rain = fr.points[fr.points["label"] == 1]
        assert len(rain) == len(fn.points)
        np.testing.assert_allclose(np.sort(rain["x"]), np.sort(fn.points["x"]))
    assert {0, 2} <= set(np.unique(raw[0].points["label"]).tolist())
    assert {"ring", "return_type", "label"} <= set(raw[0].points.dtype.names or ())


def test_features_pipeline_reads_the_session_and_counts_rise_with_the_rate(session_dir: Path) -> None:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.pipeline import compute_frame_features

    s = load_session(session_dir)
    means = {}
    for mode in ("none", "label"):
        cfg = DatasetConfig.from_session(s, recordings=["stationary"], noise=mode, cache=False)
        values = compute_frame_features(s, "stationary", cfg)["values"]
        assert values.shape == (60, 4)
        first, second = values[:30, 0], values[30:, 0]
        means[mode] = (first.mean(), second.mean())
        assert second.mean() > 1.8 * first.mean()
    assert means["none"] == means["label"]  # the label field separates exactly the rain points


def test_the_shared_fixture_session_builds_a_regression_problem(sim_session_dir: Path) -> None:
    # What `rainfall features DIR` does, on the tiny session other parts' tests use.
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.pipeline import build_problem

    s = load_session(sim_session_dir)
    problem = build_problem(DatasetConfig.from_session(s, cache=False), progress=False)
    assert len(problem.y_train) >= 20 and len(problem.y_val) >= 4
    # Every expert range of the default depth-2 tree (thresholds 10, 20, 40 mm/h) is populated.
    y = problem.y_train
    assert all(np.any((y >= lo) & (y < hi)) for lo, hi in ((0, 10), (10, 20), (20, 40), (40, 1000)))
    count = problem.X_train[:, list(problem.feature_names).index("mean_count")]
    assert np.corrcoef(count, y)[0, 1] > 0.9


def test_odometry_follows_the_figure_of_eight(session_dir: Path) -> None:
    s = load_session(session_dir)
    parked = read_poses(s.recording("stationary").bag, TOPIC_ODOM)
    moving = read_poses(s.recording("moving").bag, TOPIC_ODOM)
    assert np.allclose(parked.pos_m, parked.pos_m[0])
    step = np.linalg.norm(np.diff(moving.pos_m, axis=0), axis=1)
    np.testing.assert_allclose(step, 0.3, rtol=0.02)  # 3 m/s at 10 Hz


def test_disdrometer_log_follows_the_schedule_within_its_noise(session_dir: Path) -> None:
    s = load_session(session_dir)
    assert s.disdrometer.csv is not None
    t, rate = read_disdrometer_csv(s.disdrometer.csv, s.disdrometer.time_column, s.disdrometer.rate_column)
    assert np.all(np.diff(t) == pytest.approx(0.5))
    model = load_preset(write_preset(session_dir.parent, name="again.toml")).disdrometer
    for seg in s.segments:
        assert seg.nominal_rate_mmh is not None
        inside = (t > seg.start_s + 1.5) & (t <= seg.end_s)
        rel = rate[inside] / seg.nominal_rate_mmh - 1.0
        # +-5 % accuracy (2 sigma), drop counting (0.5 s through 1080 cm^2: as many drops as a
        # Parsivel's 10 s), 3 % shared and 2 % local fluctuation: within 4.5 sigma.
        counting_sd = drop_flux(model, seg.nominal_rate_mmh).relative_sd
        sigma = math.hypot(math.hypot(0.025, counting_sd), math.hypot(0.03, 0.02))
        assert np.all(np.abs(rel) < 4.5 * sigma), rel
    # The bag topic carries the readings that fall inside each recording.
    tb, vb = read_float_topic(s.recording("stationary").bag, TOPIC_DISDROMETER)
    sel = (t >= s.segments[0].start_s) & (t <= s.segments[1].end_s)
    np.testing.assert_allclose(tb, t[sel], atol=1e-6)
    np.testing.assert_allclose(vb, rate[sel])


def test_disdrometer_bias_and_noise_statistics(tmp_path: Path) -> None:
    from rainfall_core.simulation.disdrometer import DisdrometerModel, disdrometer_log
    from rainfall_core.simulation.schedule import TimedSegment

    seg = [TimedSegment("r", "a", 300.0, 0.0, 0.0, 20000.0)]
    sched = RateSchedule(seg, np.random.default_rng(1), transition_s=0.0, fluctuation_rel=0.0,
                         local_fluctuation_rel=0.0)
    # Drop counting off: the instrument's accuracy and bias alone (counting: test_sim_groundtruth).
    model = DisdrometerModel(interval_s=10.0, accuracy_rel=0.05, overestimate=((0.0, 0.0), (300.0, 0.32)),
                             counting_noise=False)
    t, r = disdrometer_log(model, sched, 0.0, 20000.0, np.random.default_rng(2))
    assert len(t) == 2000 and t[0] == 10.0
    assert r.mean() == pytest.approx(396.0, rel=0.01)  # "closer to 400 than the expected 300"
    assert (r / 396.0 - 1).std() == pytest.approx(0.025, rel=0.1)


def test_a_seed_reproduces_a_session_bit_for_bit(tmp_path: Path) -> None:
    preset = load_preset(write_preset(tmp_path, dur=1.0, extra=""))

    def digest(d: Path) -> dict[str, str]:
        return {str(f.relative_to(d)): hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(d.rglob("*"))
                if f.is_file()}

    a = digest(simulate_session(preset, tmp_path / "a", progress=False).root)
    b = digest(simulate_session(preset, tmp_path / "b", progress=False).root)
    c = digest(simulate_session(preset, tmp_path / "c", seed=6, progress=False).root)
    assert a == b
    # The ground-truth statistics (no frames) see exactly the log the session holds.
    from rainfall_core.simulation.groundtruth_stats import simulated_ground_truth

    _, t, r, _ = simulated_ground_truth(preset, preset.seed)
    rows = (tmp_path / "a" / "disdrometer.csv").read_text().splitlines()[1:]
    assert rows == [f"{x:.3f},{y:.3f}" for x, y in zip(t, r)]
    assert a["session.toml"] == c["session.toml"]
    assert a["bags/stationary/stationary.mcap"] != c["bags/stationary/stationary.mcap"]


@pytest.mark.parametrize("fmt", ["sqlite3", "ros1"])
def test_other_bag_formats_read_back(tmp_path: Path, fmt: str) -> None:
    preset = load_preset(write_preset(tmp_path, sensor="vlp32c", raw="none", dur=1.0, extra=""))
    s = simulate_session(preset, tmp_path / "s", fmt=fmt, progress=False)
    bag = s.recording("stationary").bag
    assert bag.name == ("stationary.bag" if fmt == "ros1" else "stationary")
    assert s.topics.cloud == TOPIC_NOISE and s.topics.noise == TOPIC_NOISE
    frames = list(iter_clouds(bag, TOPIC_NOISE))
    assert len(frames) == 20 and sum(len(f.points) for f in frames) > 100


def test_secondary_rates_reach_the_disdrometer_overestimation(tmp_path: Path) -> None:
    preset = load_preset(Path(__file__).parents[1] / "sample_configs" / "sim_secondary.toml")
    assert preset.sensor.name == "vlp32c" and preset.sensor.n_beams == 32 * 1800
    assert max(s.rate_mmh for r in preset.recordings for s in r.segments) >= 300.0
    assert preset.disdrometer.bias(np.array([300.0]))[0] > 0.25


def test_size_estimate_reported_before_writing_matches_the_bags(tmp_path: Path) -> None:
    from rainfall_core.simulation import estimate_bytes

    preset = load_preset(write_preset(tmp_path, dur=5.0, extra=""))
    lines: list[tuple[str, bool]] = []  # the note callback, never a print: (line, bags written yet?)
    s = simulate_session(preset, tmp_path / "s", progress=False,
                         note=lambda line: lines.append((line, (tmp_path / "s").exists())))
    assert len(lines) == 1 and "expected size about" in lines[0][0] and not lines[0][1]
    actual = sum(f.stat().st_size for f in (s.root / "bags").rglob("*") if f.is_file())
    assert estimate_bytes(preset)["total"] == pytest.approx(actual, rel=0.3)


def test_shipped_presets_load_and_fit_their_budgets() -> None:
    from rainfall_core.simulation import estimate_bytes

    root = Path(__file__).parents[1] / "sample_configs"
    primary = load_preset(root / "sim_primary.toml")
    assert primary.n_frames == 27000
    assert [r.platform for r in primary.recordings] == ["stationary", "moving"]
    assert estimate_bytes(primary)["total"] < 3 * 2**30
    demo = load_preset(root / "sim_demo.toml")
    assert demo.raw.mode != "none" and estimate_bytes(demo)["total"] < 1536 * 2**20
    plans = plan_session(demo)
    assert all(s.end_s - s.start_s >= 60.0 for p in plans for s in p.segments)
    # Every expert range of the default depth-2 tree (thresholds 10, 20, 40 mm/h) has a segment.
    rates = [s.rate_mmh for p in plans for s in p.segments]
    assert all(any(lo <= r < hi for r in rates) for lo, hi in ((0, 10), (10, 20), (20, 40), (40, 1000)))


# --------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("edit, message", [
    (('sensor = "vls128"', 'sensor = "hdl64"'), "unknown sensor 'hdl64'"),
    (("rates_mmh = [15.0, 50.0]", "rates_mmh = [15.0, -5.0]"), "rain rates must be >= 0"),
    (("rates_mmh = [15.0, 50.0]", 'rates_mmh = [15.0, "heavy"]'), "must be a number"),
    (("rates_mmh = [15.0, 50.0]", "rates_mmh = []"), "empty list"),
    (("segment_duration_s = 3.0", "segment_duration_s = 0.0"), "is empty"),
    (('raw_cloud = "cropped"', 'raw_cloud = "everything"'), "raw_cloud"),
    (("seed = 5", "seed = 5\nspeed = 3"), "unknown key(s) speed"),
])
def test_bad_presets_are_rejected_with_a_clear_message(tmp_path: Path, edit, message) -> None:
    p = write_preset(tmp_path, extra="")
    p.write_text(p.read_text().replace(*edit), encoding="utf-8")
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_preset(p)


def test_overlapping_segments_are_rejected(tmp_path: Path) -> None:
    extra = """
[[recordings]]
name = "explicit"
[[recordings.segments]]
rate_mmh = 15.0
duration_s = 10.0
start_offset_s = 0.0
[[recordings.segments]]
rate_mmh = 30.0
duration_s = 10.0
start_offset_s = 5.0
"""
    with pytest.raises(ConfigError, match="overlaps the previous one"):
        load_preset(write_preset(tmp_path, extra=extra))


def test_non_empty_output_folder_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    preset = load_preset(write_preset(tmp_path, dur=1.0, extra=""))
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(OutputExistsError, match="not empty"):
        simulate_session(preset, out, progress=False)
    assert [f.name for f in out.iterdir()] == ["keep.txt"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["out", "p.toml"]  # no partial folder left


def test_cli_simulates_and_reports_bad_input_in_one_line(tmp_path: Path, capsys) -> None:
    p = write_preset(tmp_path, raw="none", extra="")
    out = tmp_path / "cli"
    assert main(["simulate", str(p), "--out", str(out), "--segment-duration", "1", "--rates", "10,20,40",
                 "--seed", "3", "--quiet"]) == 0
    s = load_session(out)
    assert [seg.nominal_rate_mmh for seg in s.segments] == [10.0, 20.0, 40.0]
    assert all(seg.duration_s == pytest.approx(1.0) for seg in s.segments)
    capsys.readouterr()
    for args, message in ((["--rates", "10,abc"], "'abc' is not a number"),
                          (["--rates", "10,-1"], "rain rates must be >= 0"),
                          (["--segment-duration", "0"], "must be > 0"),
                          (["--seed", "x"], "not an integer")):
        target = tmp_path / "bad"
        assert main(["simulate", str(p), "--out", str(target), "--quiet", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
        assert not target.exists()
    assert main(["simulate", str(p), "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err


def test_the_session_cache_never_hands_out_a_session_of_older_physics(tmp_path: Path, monkeypatch) -> None:
    from rainfall_core.simulation import cache

    preset = tmp_path / "p.toml"
    preset.write_text("[simulation]\nsensor = 'vls128'\n", encoding="utf-8")
    now = cache.session_key(preset, 1)
    folder = tmp_path / now
    folder.mkdir()
    (folder / cache.COMPLETE_MARKER).write_text(cache._marker_text(preset, 1), encoding="utf-8")
    assert cache.is_complete(folder, preset, 1)
    # A simulator whose physics changed has another version: another key, and the old folder is stale.
    monkeypatch.setattr(cache, "SIMULATOR_VERSION", cache.SIMULATOR_VERSION + 1)
    assert cache.session_key(preset, 1) != now and not cache.is_complete(folder, preset, 1)
