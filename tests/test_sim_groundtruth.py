"""The simulated ground truth: rate fluctuation calibrated to the paper's filtered trace, the
local component at the disdrometer's post, and the drop-counting noise of the disdrometer.

Everything here runs on rate schedules and disdrometer logs only (no lidar frames)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad

from rainfall_core.simulation import load_preset
from rainfall_core.simulation.disdrometer import DisdrometerModel, disdrometer_log
from rainfall_core.simulation.groundtruth_stats import (
    filtered_trace_change_mmh,
    ground_truth_floor_mmh,
    segment_mean_rates,
    simulated_ground_truth,
)
from rainfall_core.simulation.schedule import RateSchedule, TimedSegment

ROOT = Path(__file__).parents[1]


def test_primary_filtered_trace_moves_about_3_5_mmh_between_10_s_readings() -> None:
    # The paper (Sec. IV-B): the filtered ground truth changes 3.5 mm/h on average between
    # consecutive 10 s readings at 15-50 mm/h. Eight seeds of the primary preset's schedule and log.
    preset = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
    assert preset.disdrometer.interval_s == 10.0 and preset.disdrometer.counting_noise
    per_rate = filtered_trace_change_mmh(preset, range(8))
    assert sorted(per_rate) == [15.0, 30.0, 50.0]
    mean = float(np.mean(list(per_rate.values())))
    assert 3.0 < mean < 4.0, per_rate
    # Relative fluctuation: the trace moves more at higher rates.
    assert per_rate[15.0] < per_rate[30.0] < per_rate[50.0]
    # The former model (4 % fluctuation, instrument noise only) was ten times too calm.
    calm = dataclasses.replace(preset, fluctuation=dataclasses.replace(
        preset.fluctuation, fluctuation_rel=0.04, local_fluctuation_rel=0.0),
        disdrometer=dataclasses.replace(preset.disdrometer, counting_noise=False))
    assert np.mean(list(filtered_trace_change_mmh(calm, range(4)).values())) < 1.0


def _expected_counting_spread(rate_mmh: float, area_cm2: float, interval_s: float) -> tuple[float, float]:
    """(mean drop count, relative sd of the counted rate) from the Marshall-Palmer DSD and the
    Atlas fall speed, integrated independently of the simulator's tables."""
    lam = 4.1 * rate_mmh ** -0.21

    def raw_flux(d: float) -> float:
        return 8000.0 * math.exp(-lam * d) * max(9.65 - 10.3 * math.exp(-0.6 * d), 0.0)

    # N0 scaled so the drops carry their label: R = 6 pi 1e-4 int v D^3 N dD.
    scale = rate_mmh / (6.0 * math.pi * 1e-4 * quad(lambda d: raw_flux(d) * d ** 3, 0.0, 6.0, limit=200)[0])

    def flux(d: float) -> float:
        return scale * raw_flux(d)

    n = quad(flux, 0.0, 6.0, limit=200)[0] * area_cm2 * 1e-4 * interval_s
    m3 = quad(lambda d: flux(d) * d ** 3, 0.0, 6.0, limit=200)[0]
    m6 = quad(lambda d: flux(d) * d ** 6, 0.0, 6.0, limit=200)[0]
    m0 = quad(flux, 0.0, 6.0, limit=200)[0]
    # Compound Poisson sum of drop volumes: var = n E[V^2], mean = n E[V].
    return n, math.sqrt((m6 / m0) / (n * (m3 / m0) ** 2))


@pytest.mark.parametrize("rate", [15.0, 50.0])
def test_drop_counting_noise_has_the_spread_the_dsd_predicts(rate: float) -> None:
    seg = [TimedSegment("r", "a", rate, 0.0, 0.0, 30000.0)]
    sched = RateSchedule(seg, np.random.default_rng(1), transition_s=0.0, fluctuation_rel=0.0,
                         local_fluctuation_rel=0.0)
    model = DisdrometerModel(interval_s=10.0, accuracy_rel=0.0, sampling_area_cm2=54.0)
    _, r = disdrometer_log(model, sched, 0.0, 30000.0, np.random.default_rng(2))
    n, rel_sd = _expected_counting_spread(rate, 54.0, 10.0)
    assert 200 < n < 500 and 0.1 < rel_sd < 0.2  # a few hundred drops, 12-17 % spread
    assert r.mean() == pytest.approx(rate, rel=0.01)  # unbiased
    assert (r / rate - 1.0).std() == pytest.approx(rel_sd, rel=0.08)
    # A few large drops carry the volume: the counted rate is skewed to the right.
    assert np.mean(r > rate) < 0.5
    # A four times larger beam counts four times as many drops: half the spread.
    big = dataclasses.replace(model, sampling_area_cm2=216.0)
    _, rb = disdrometer_log(big, sched, 0.0, 30000.0, np.random.default_rng(3))
    assert (rb / rate - 1.0).std() == pytest.approx(rel_sd / 2.0, rel=0.08)
    # Without counting noise (and accuracy) the reading is the mean rate itself.
    exact = dataclasses.replace(model, counting_noise=False)
    _, re = disdrometer_log(exact, sched, 0.0, 1000.0, np.random.default_rng(4))
    np.testing.assert_allclose(re, rate)


def _ou_interval_mean_var(sigma: float, tau_s: float, t_s: float) -> float:
    """Variance of the mean of an OU process over an interval of length t_s."""
    x = t_s / tau_s
    return 2.0 * sigma ** 2 * (x - 1.0 + math.exp(-x)) / x ** 2


def test_the_local_component_makes_the_disdrometer_differ_from_the_lidar_volume() -> None:
    seg = [TimedSegment("r", "a", 30.0, 0.0, 0.0, 40000.0)]
    sched = RateSchedule(seg, np.random.default_rng(5), transition_s=0.0, fluctuation_rel=0.2,
                         fluctuation_time_s=30.0, local_fluctuation_rel=0.15, local_fluctuation_time_s=10.0)
    t = np.arange(100.0, 39900.0, 1.0)
    y = (sched.local_rate(t) - sched.rate(t)) / 30.0
    assert y.std() == pytest.approx(0.15, rel=0.08)
    lag = 10
    assert np.corrcoef(y[:-lag], y[lag:])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.06)
    # The shared part is the same for both: lidar volume and post move together.
    x = sched.rate(t) / 30.0 - 1.0
    assert x.std() == pytest.approx(0.2, rel=0.15) and abs(np.corrcoef(x, y)[0, 1]) < 0.1
    # The disdrometer (counting and accuracy off) reads the 10 s mean at its post: its difference
    # from the lidar volume's 10 s mean has the spread of the local process averaged over 10 s.
    model = DisdrometerModel(interval_s=10.0, accuracy_rel=0.0, counting_noise=False)
    tr, reading = disdrometer_log(model, sched, 0.0, 40000.0, np.random.default_rng(6))
    np.testing.assert_allclose(reading, np.round(sched.mean_rate(tr - 10.0, tr, local=True), 3), atol=1e-9)
    diff = reading / 30.0 - sched.mean_rate(tr - 10.0, tr) / 30.0
    assert diff.std() == pytest.approx(math.sqrt(_ou_interval_mean_var(0.15, 10.0, 10.0)), rel=0.1)
    # Without the local component they agree.
    same = RateSchedule(seg, np.random.default_rng(5), transition_s=0.0, fluctuation_rel=0.2,
                        fluctuation_time_s=30.0, local_fluctuation_rel=0.0)
    np.testing.assert_array_equal(same.local_rate(t), same.rate(t))
    np.testing.assert_array_equal(same.rate(t), sched.rate(t))  # the shared draw comes first


@pytest.mark.slow
def test_primary_ground_truth_meets_both_facts_of_the_paper_and_keeps_its_set_points() -> None:
    # With readings centred on their interval: trace change 3.5 +- 0.5 mm/h and a target-vs-truth
    # floor <= 2.5 mm/h (the paper's model reaches 2.4-3.5 mm/h); every segment's mean true rate
    # within 15 % of its label. Twelve seeds, as in the calibration (schedule's docstring).
    preset = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
    change = filtered_trace_change_mmh(preset, range(12))
    floor = ground_truth_floor_mmh(preset, range(12))
    assert 3.0 <= float(np.mean(list(change.values()))) <= 4.0, change
    assert float(np.sqrt(np.mean(np.square(list(floor.values()))))) <= 2.5, floor
    for rate, means in segment_mean_rates(preset, range(12)).items():
        assert np.all(np.abs(np.asarray(means) / rate - 1.0) < 0.15), (rate, means)
    # The 5 s lag of uncentred end-stamped readings alone raises the floor (the former pipeline).
    lagged = ground_truth_floor_mmh(preset, range(12), centre=False)
    assert float(np.sqrt(np.mean(np.square(list(lagged.values()))))) > \
        float(np.sqrt(np.mean(np.square(list(floor.values()))))) + 0.3


def test_centring_moves_each_reading_to_the_middle_of_its_interval() -> None:
    from rainfall_core.preprocess.ground_truth import centre_readings

    t = np.array([10.0, 20.0, 30.0])
    np.testing.assert_allclose(centre_readings(t, "end"), [5.0, 15.0, 25.0])
    np.testing.assert_allclose(centre_readings(t, "start"), [15.0, 25.0, 35.0])
    np.testing.assert_allclose(centre_readings(t, "mid"), t)
    np.testing.assert_allclose(centre_readings(t, "end", 4.0), [8.0, 18.0, 28.0])
    # The simulated logger stamps where its preset says, so centring recovers the same times.
    preset = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
    stamped = {s: simulated_ground_truth(dataclasses.replace(preset, disdrometer=dataclasses.replace(
        preset.disdrometer, stamp=s)), 2)[1] for s in ("end", "start", "mid")}
    for s, times in stamped.items():
        np.testing.assert_allclose(centre_readings(times, s, 10.0), stamped["mid"])


def test_the_preset_carries_the_documented_defaults(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text('[simulation]\nsensor = "vls128"\n[[recordings]]\nname = "s"\nrates_mmh = [15.0]\n'
                 'segment_duration_s = 60.0\n', encoding="utf-8")
    preset = load_preset(p)
    fl = preset.fluctuation
    assert (fl.fluctuation_rel, fl.fluctuation_time_s, fl.local_fluctuation_rel, fl.local_fluctuation_time_s) == \
        (0.5, 40.0, 0.0, 10.0)
    assert preset.disdrometer.sampling_area_cm2 == 54.0 and preset.disdrometer.counting_noise
    assert preset.disdrometer.stamp == "end"
    primary = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
    assert primary.fluctuation == fl
    p.write_text(p.read_text() + "[disdrometer]\nsampling_area_cm2 = 0.0\n", encoding="utf-8")
    from rainfall_core.errors import ConfigError

    with pytest.raises(ConfigError, match="sampling_area_cm2"):
        load_preset(p)


def test_a_seed_reproduces_the_ground_truth_log() -> None:
    preset = load_preset(ROOT / "sample_configs" / "sim_demo.toml")
    _, t1, r1, _ = simulated_ground_truth(preset, 3)
    _, t2, r2, _ = simulated_ground_truth(preset, 3)
    _, _, r3, _ = simulated_ground_truth(preset, 4)
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(r1, r3)


def test_a_session_shorter_than_one_reading_has_an_empty_log() -> None:
    """3 s of rain and a 10 s disdrometer: no reading (``rainfall simulate --segment-duration 3``
    writes an empty log, and ``features`` names it), not a crash."""
    sched = RateSchedule([TimedSegment("r", "a", 20.0, 0.0, 0.0, 3.0)], np.random.default_rng(1))
    t, r = disdrometer_log(DisdrometerModel(interval_s=10.0), sched, 0.0, 3.0, np.random.default_rng(2))
    assert t.shape == r.shape == (0,)
