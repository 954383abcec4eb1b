"""Simulator building blocks: drop size distributions, extinction, the detectable-drop process,
ray casting, return logic, wet surfaces, rate schedule and trajectories."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rainfall_core.errors import ConfigError
from rainfall_core.simulation.rain import Q_MAX, DetectionTable, make_dsd, wet_reflectivity
from rainfall_core.simulation.returns import RT_BOTH, RT_LAST, RT_SECOND, RT_STRONGEST, select_returns
from rainfall_core.simulation.scene import Box, Cylinder, Plane, cast, distance_to, make_scene
from rainfall_core.simulation.schedule import RateSchedule, TimedSegment
from rainfall_core.simulation.sensors import load_sensor
from rainfall_core.simulation.trajectory import FigureOfEight


def test_marshall_palmer_concentration_and_extinction_match_the_literature() -> None:
    d15, d50 = make_dsd("marshall-palmer", 15.0), make_dsd("marshall-palmer", 50.0)
    # Marshall-Palmer's N0 = 8000 m^-3 mm^-1 gives ~3400 m^-3 at 15 mm/h and ~4400 at 50, but those
    # drops carry 1.13-1.15 R by their Atlas fall speed: normalized, N0 is ~12 % lower.
    for d, rate, raw_total in ((d15, 15.0, 3400), (d50, 50.0, 4400)):
        assert d.implied_rate_mmh() == pytest.approx(rate, rel=1e-9)
        assert 1.05 < 8000.0 / d.n0 < 1.17
        assert d.total_per_m3() == pytest.approx(raw_total * d.n0 / 8000.0, rel=0.03)
    assert d15.extinction_per_m() == pytest.approx(math.pi * d15.n0 / d15.lam_per_mm ** 3 * 1e-6, rel=0.02)
    assert 1.5e-3 < d15.extinction_per_m() < 2.5e-3 < 3.5e-3 < d50.extinction_per_m() < 5e-3
    assert d50.mean_diameter_mm() > d15.mean_diameter_mm()


def test_gamma_distribution_carries_the_requested_rate() -> None:
    for rate in (5.0, 30.0, 160.0):
        dsd = make_dsd("gamma", rate, mu=2.0)
        assert dsd.implied_rate_mmh() == pytest.approx(rate, rel=1e-6)
    assert make_dsd("gamma", 50.0).mean_diameter_mm() > make_dsd("gamma", 15.0).mean_diameter_mm()


def test_bad_dsd_inputs_are_rejected() -> None:
    with pytest.raises(ConfigError, match="unknown drop size distribution"):
        make_dsd("lognormal", 10.0)
    with pytest.raises(ConfigError, match="> 0"):
        make_dsd("marshall-palmer", 0.0)


def test_detectable_drops_are_a_poisson_process_with_the_tabulated_mean() -> None:
    sensor = load_sensor("vls128")
    table = DetectionTable(sensor, make_dsd("marshall-palmer", 30.0))
    rng = np.random.default_rng(0)
    n_beams = 50_000
    counts = []
    for _ in range(40):
        beam, r, d, p = table.sample(rng, n_beams)
        counts.append(len(beam))
        assert np.all(p > sensor.threshold) and np.all(r >= sensor.min_range_m)
        assert np.all((d > 0) & (d <= 6.0)) and np.all((beam >= 0) & (beam < n_beams))
    expected = table.per_beam * n_beams
    assert np.mean(counts) == pytest.approx(expected, rel=0.05)
    # Poisson: variance equals the mean (within sampling error of 40 draws).
    assert np.var(counts, ddof=1) == pytest.approx(expected, rel=0.6)


def test_cell_sum_tail_matches_a_brute_force_sum_of_the_drops_in_one_pulse_cell() -> None:
    # The FFT compound-Poisson tail against drawing every drop of many cells at 3 m, 50 mm/h.
    sensor = load_sensor("vls128")
    dsd = make_dsd("marshall-palmer", 50.0)
    table = DetectionTable(sensor, dsd)
    r = 3.0
    tail = -np.expm1(-np.interp(r, table.range_m, table.cell_sum_per_m) * sensor.pulse_length_m)
    assert 1e-4 < tail < 1e-2
    rng = np.random.default_rng(11)
    bh, bv = sensor.beam_widths_m(np.array(r), 50.0)
    lam = dsd.total_per_m3() * np.pi * bh * bv / 8.0 * Q_MAX * sensor.pulse_length_m  # drops per cell
    n_cells = 1_200_000
    counts = rng.poisson(lam, n_cells)
    n = int(counts.sum())
    grid = np.linspace(0.0, dsd.d_max_mm, 20001)
    cdf = np.cumsum(dsd.density(grid))
    d = np.interp(rng.random(n) * cdf[-1], cdf, grid)
    p = 2.0 * table.p0(d, np.full(n, r)) * np.exp(-rng.random(n) * Q_MAX)
    sub = np.where(p < sensor.threshold, p, 0.0)  # single drops above the threshold: the other channel
    sums = np.bincount(np.repeat(np.arange(n_cells), counts), weights=sub, minlength=n_cells)
    brute = float(np.mean(sums >= sensor.threshold))
    assert brute == pytest.approx(tail, rel=0.15)


def test_cell_sums_add_echoes_where_single_drops_fade() -> None:
    sensor = load_sensor("vls128")
    with_sums = DetectionTable(sensor, make_dsd("marshall-palmer", 50.0))
    _, r, _, p = with_sums.sample(np.random.default_rng(1), 200_000)
    assert np.all(p > sensor.threshold)
    no_sums = DetectionTable(dataclasses.replace(sensor, pulse_length_m=0.0), make_dsd("marshall-palmer", 50.0))
    assert no_sums.cell_sum_per_m.max() == 0.0
    # A single drop's echo falls as r^-4 once the beam is wider than the drop, a cell's sum as
    # r^-2: beyond 12 m the sums return more echoes than single drops do; in all, a tenth to four
    # fifths of the echoes at 50 mm/h.
    far = with_sums.range_m > 12.0
    assert 0.0 < no_sums.single_per_m[far].sum() < with_sums.cell_sum_per_m[far].sum()
    share = with_sums.cell_sum_per_m.sum() / with_sums.density_per_m.sum()
    assert 0.1 < share < 0.8


def test_near_field_detects_a_constant_reflectivity_and_the_far_field_the_10pct_range() -> None:
    sensor = load_sensor("vls128")
    full = sensor.full_overlap_range_m
    assert full == pytest.approx(sensor.range_10pct_m * math.sqrt(sensor.near_floor / 0.1))
    g = sensor.form_factor(np.array([1.0, full / 2, full, 2 * full]))
    np.testing.assert_allclose(g, [(1.0 / full) ** 2, 0.25, 1.0, 1.0])
    # Inside the full-overlap range the sensor detects down to one reflectivity step (1/110) ...
    np.testing.assert_allclose(sensor.reflectivity_threshold(np.array([1.0, 3.0, 10.0])), 1.0 / 110.0)
    # ... beyond it a 10 % target is at the threshold exactly at the stated range.
    assert sensor.reflectivity_threshold(np.array(sensor.range_10pct_m)) == pytest.approx(0.1)
    # A 20 % surface at 1.5 m (the car body) is detected; a 1 mm drop on the beam axis there is not,
    # a 3 mm one is (covered fraction 2 D^2 / (b_h b_v) times the drop's backscatter).
    assert 0.2 * sensor.form_factor(np.array(1.5)) / 1.5 ** 2 > 10 * sensor.threshold
    table = DetectionTable(sensor, make_dsd("marshall-palmer", 50.0))
    axis = 2.0 * table.p0(np.array([1.0, 3.0]), np.array(1.5))
    assert axis[0] < sensor.threshold < axis[1]


def test_the_retired_overlap_keys_are_refused_with_a_hint() -> None:
    from rainfall_core.config import Section

    with pytest.raises(ConfigError, match="overlap_range_m' is gone.*near_floor"):
        load_sensor("vls128", Section({"overlap_range_m": 5.0}, "preset.toml [sensor]"))


def test_ray_casting_against_plane_box_hollow_box_and_cylinder() -> None:
    dirs = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    origin = np.array([0.0, 0.0, 2.0])
    prims = (Plane("floor", (0, 0, 0), (0, 0, 1)), Box("box", (5, -1, 0), (6, 1, 4)),
             Cylinder("pole", 0.0, 3.0, 0.5, 0.0, 5.0), Box("room", (-10, -10, -1), (10, 10, 8), hollow=True))
    hit = cast(prims, origin, dirs)
    np.testing.assert_allclose(hit.range_m, [2.0, 5.0, 2.5, 10.0])
    np.testing.assert_array_equal(hit.index, [0, 1, 2, 3])
    np.testing.assert_allclose(hit.cos_inc, [1.0, 1.0, 1.0, 1.0])
    # A ray grazing the floor at 30 degrees: cos(incidence) = sin(30 deg).
    d = np.array([[math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))]])
    h = cast(prims[:1], origin, d)
    assert h.range_m[0] == pytest.approx(4.0) and h.cos_inc[0] == pytest.approx(0.5)
    assert distance_to(prims[2], origin) == pytest.approx(2.5)
    assert distance_to(prims[3], origin) == pytest.approx(3.0)


def test_the_vehicle_blocks_steep_beams_and_the_hall_encloses_the_sensor() -> None:
    sensor = load_sensor("vls128")
    scene = make_scene("hall")
    dirs = sensor.beam_directions()
    mount = np.asarray(scene.sensor_mount_m)
    ego = cast(scene.vehicle, mount, dirs)
    world = cast(scene.world, mount, dirs)
    assert np.all(np.isfinite(world.range_m))  # every beam ends on a surface of the hall
    steep = dirs[:, 2] < -math.sin(math.radians(20))
    assert np.all(np.isfinite(ego.range_m[steep])) and np.all(ego.range_m[steep] < 3.0)
    assert not np.isfinite(ego.range_m[dirs[:, 2] > 0]).any()


def test_return_modes() -> None:
    # beam 0: weak drop at 2 m in front of a strong wall at 10 m; beam 1: two drops, no wall;
    # beam 2: a single echo; beam 3: strong drop in front of a weak far target.
    beam = np.array([0, 0, 1, 1, 2, 3, 3])
    rng_m = np.array([2.0, 10.0, 1.5, 2.5, 4.0, 1.2, 30.0])
    power = np.array([1.0, 5.0, 2.0, 1.5, 3.0, 9.0, 1.0])
    keep, rt = select_returns(beam, rng_m, power, "strongest")
    assert sorted(keep.tolist()) == [1, 2, 4, 5] and set(rt.tolist()) == {RT_STRONGEST}
    keep, rt = select_returns(beam, rng_m, power, "last")
    assert sorted(keep.tolist()) == [1, 3, 4, 6] and set(rt.tolist()) == {RT_LAST}
    keep, rt = select_returns(beam, rng_m, power, "dual")
    got = dict(zip(keep.tolist(), rt.tolist()))
    # beam 0: the wall is strongest and last, the drop is kept as second strongest.
    assert got[1] == RT_BOTH and got[0] == RT_SECOND
    assert got[2] == RT_STRONGEST and got[3] == RT_LAST
    assert got[4] == RT_BOTH
    assert got[5] == RT_STRONGEST and got[6] == RT_LAST
    assert len(got) == 7


def test_wet_surfaces_reflect_less_and_least_at_grazing_incidence() -> None:
    rho, cos = np.array([0.3, 0.3]), np.array([1.0, 0.1])
    dry = wet_reflectivity(rho, cos, 0.0)
    wet15, wet50 = wet_reflectivity(rho, cos, 15.0), wet_reflectivity(rho, cos, 50.0)
    np.testing.assert_allclose(dry, rho * cos)
    assert np.all(wet50 < wet15) and np.all(wet15 < dry)
    assert wet50[1] / dry[1] < wet50[0] / dry[0]  # grazing returns lose more


def _segments() -> list[TimedSegment]:
    return [TimedSegment("r", "a", 15.0, 0.0, 0.0, 600.0), TimedSegment("r", "b", 50.0, 600.0, 600.0, 1200.0)]


def test_schedule_ramps_between_set_points_and_fluctuates_around_them() -> None:
    sched = RateSchedule(_segments(), np.random.default_rng(3), transition_s=60.0, fluctuation_rel=0.04,
                         fluctuation_time_s=30.0)
    assert sched.setpoint(0.0) == pytest.approx(0.0)
    assert sched.setpoint(30.0) == pytest.approx(7.5)
    assert sched.setpoint(300.0) == pytest.approx(15.0)
    assert sched.setpoint(630.0) == pytest.approx(32.5)
    assert sched.setpoint(1000.0) == pytest.approx(50.0)
    t = np.arange(700.0, 1200.0, 1.0)
    rel = sched.rate(t) / 50.0 - 1.0
    assert 0.01 < rel.std() < 0.08 and abs(rel.mean()) < 0.04
    # Correlated over its correlation time: neighbouring seconds are close.
    assert np.corrcoef(rel[:-1], rel[1:])[0, 1] > 0.9
    flat = RateSchedule(_segments(), np.random.default_rng(3), fluctuation_rel=0.0)
    np.testing.assert_allclose(flat.rate(t), 50.0)


def test_figure_of_eight_is_closed_and_driven_at_constant_speed() -> None:
    traj = FigureOfEight(half_length_m=15.0, half_width_m=8.0, speed_mps=3.0)
    lap_s = traj.lap_m / 3.0
    t = np.linspace(0.0, lap_s, 2001)
    xy = np.array([traj.pose(float(x)).position_m[:2] for x in t])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.std() / step.mean() < 0.02
    np.testing.assert_allclose(xy[0], xy[-1], atol=1e-3)
    assert xy[:, 0].max() == pytest.approx(15.0, abs=0.05) and np.abs(xy[:, 1]).max() < 8.0
    # It crosses itself at the centre twice per lap: a figure of eight.
    assert np.sum(np.linalg.norm(xy, axis=1) < 0.1) >= 2
    pose = traj.pose(1.0)
    assert np.linalg.norm(pose.velocity_mps) == pytest.approx(3.0)
    assert pose.body_velocity()[0] == pytest.approx(3.0) and abs(pose.body_velocity()[1]) < 1e-9


def test_detection_tables_are_reused_and_their_number_is_bounded() -> None:
    from rainfall_core.simulation.rain import TableCache

    cache = TableCache(load_sensor("vlp32c"), max_tables=3)
    first = cache.get(15.0)
    assert cache.get(15.04) is first  # within the 1 % quantization step
    assert cache.get(0.0) is None
    for rate in (20.0, 25.0, 30.0, 35.0):
        cache.get(rate)
    assert len(cache._tables) == 3 and cache.get(15.0) is not first  # least recently used went first
    assert cache.get(35.0) is cache.get(35.0)


def test_echoes_closer_than_the_dual_return_separation_are_one_return() -> None:
    from rainfall_core.simulation.returns import merge_close_echoes

    beam = np.array([0, 0, 1, 1, 2, 2, 2, 3])
    rng_m = np.array([5.0, 5.6, 2.0, 3.5, 4.0, 4.5, 4.9, 7.0])
    power = np.array([1.0, 2.0, 1.0, 3.0, 3.0, 2.0, 1.0, 1.0])
    keep = merge_close_echoes(beam, rng_m, power, 1.0)
    # beam 0: 0.6 m apart, the weaker goes; beam 1: 1.5 m apart, both stay; beam 2: 4.0 strongest,
    # 4.5 merged into it, 4.9 too (0.9 m from the kept 4.0); beam 3: alone.
    np.testing.assert_array_equal(keep, [False, True, True, True, True, False, False, True])
    assert merge_close_echoes(beam, rng_m, power, 0.0).all()


def test_facility_drops_carry_their_rate_and_need_their_sizes(tmp_path) -> None:
    from rainfall_core.simulation import load_preset
    from rainfall_core.simulation.rain import facility_d0_mm

    table = ((30.0, 0.64), (80.0, 1.4))
    assert facility_d0_mm(table, 10.0) == 0.64 and facility_d0_mm(table, 55.0) == pytest.approx(1.02)
    d = make_dsd("facility", 50.0, mu=3.0, d0_mm=facility_d0_mm(table, 50.0))
    assert d.implied_rate_mmh() == pytest.approx(50.0, rel=1e-9)
    # Median volume diameter D0 = (3.67 + mu) / Lambda: half the water in drops below it.
    grid = np.linspace(0.0, d.d_max_mm, 20001)
    vol = np.cumsum(d.density(grid) * grid ** 3)
    assert np.interp(0.5 * vol[-1], vol, grid) == pytest.approx(facility_d0_mm(table, 50.0), rel=0.02)
    # Nozzle drops of ~1 mm: far fewer drops of 2 mm and more than natural rain of the same rate.
    mp = make_dsd("marshall-palmer", 50.0)
    big = grid >= 2.0
    assert np.trapezoid(d.density(grid[big]), grid[big]) < 0.1 * np.trapezoid(mp.density(grid[big]), grid[big])
    with pytest.raises(ConfigError, match="median volume diameter"):
        make_dsd("facility", 30.0)
    p = tmp_path / "p.toml"
    p.write_text('[simulation]\nsensor = "vls128"\n[rain]\ndsd = "facility"\n'
                 '[[recordings]]\nname = "s"\nrates_mmh = [30.0]\nsegment_duration_s = 60.0\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="facility_d0_mm"):
        load_preset(p)
    sizes = 'dsd = "facility"\nfacility_d0_mm = [[30.0, 0.64], [80.0, 1.4]]'
    p.write_text(p.read_text().replace('dsd = "facility"', sizes))
    assert load_preset(p).rain.facility_d0_mm == table
