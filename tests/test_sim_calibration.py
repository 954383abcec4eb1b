"""Simulated frames against the facts they must meet (none of them fitted: the physics is the link
budget, ``rain.py`` / ``sensors.py``): how the features move with the rate, where the rain points
are and how bright they are, return modes, raw cloud labels, moving platform."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rainfall_core.features.frame import frame_features
from rainfall_core.features.normalizer import MstNormalizer
from rainfall_core.preprocess.crop import CropBox, crop
from rainfall_core.simulation.frame import FrameSimulator, RawCloudOptions
from rainfall_core.simulation.scene import LABEL_EGO, LABEL_RAIN, LABEL_STATIC, make_scene
from rainfall_core.simulation.sensors import load_sensor
from rainfall_core.simulation.trajectory import FigureOfEight, Stationary

BOX = CropBox(size_m=10.0, z_min_m=-1.0, z_max_m=4.0)
N_FRAMES = 40


@pytest.fixture(scope="module")
def features_by_rate() -> dict[float, np.ndarray]:
    """(N_FRAMES, 4) per-frame features [count, intensity, range, mst] at 15, 30 and 50 mm/h."""
    sim = FrameSimulator(load_sensor("vls128"), make_scene("hall"))
    norm = MstNormalizer.for_box(BOX)
    rng = np.random.default_rng(2024)
    pose = Stationary().pose(0.0)
    out = {}
    for rate in (15.0, 30.0, 50.0):
        out[rate] = np.array([frame_features(crop(sim.frame(rng, rate, pose).noise, BOX), BOX, norm)
                              for _ in range(N_FRAMES)])
    return out


def test_rain_points_per_frame_are_of_the_papers_order(features_by_rate) -> None:
    # Not a calibration target (nothing is fitted to counts): the link budget's prediction stays
    # of the order of the paper's example frames, 524 (moderate) and 2093 (dense) points in the 10 m box.
    c15 = features_by_rate[15.0][:, 0].mean()
    c50 = features_by_rate[50.0][:, 0].mean()
    assert 100 < c15 < 3000
    assert 500 < c50 < 10000
    assert c50 / c15 > 2.0


def _welch_t(a: np.ndarray, b: np.ndarray) -> float:
    return float((b.mean() - a.mean()) / np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)))


def test_every_feature_changes_with_the_rate(features_by_rate) -> None:
    lo, hi = features_by_rate[15.0], features_by_rate[50.0]
    t = [_welch_t(lo[:, k], hi[:, k]) for k in range(4)]
    # Every feature moves significantly between 15 and 50 mm/h: more points, brighter ones (more
    # large drops), reaching farther out (large drops are seen farther: the mean range rises slowly).
    assert all(abs(v) > 3.5 for v in t), t
    assert t[0] > 0 and t[1] > 0 and t[2] > 0, t


def test_counts_grow_monotonically_through_the_primary_rates(features_by_rate) -> None:
    means = [features_by_rate[r][:, 0].mean() for r in (15.0, 30.0, 50.0)]
    assert means[0] < means[1] < means[2]


def test_rain_points_sit_close_to_the_sensor_at_the_low_end_of_the_reflectivity_scale() -> None:
    sim = FrameSimulator(load_sensor("vls128"), make_scene("hall"))
    rng = np.random.default_rng(5)
    noise = np.concatenate([sim.frame(rng, 50.0, Stationary().pose(0.0)).noise for _ in range(3)])
    r = np.sqrt(noise["x"] ** 2 + noise["y"] ** 2 + noise["z"] ** 2)
    assert np.all(r >= 1.0 - 1e-3)  # the 1 m minimum range
    # Drop echoes are densest where the beam is narrowest: most within a few metres (the facts:
    # 76-91 % at 1-3 m in an independent model over a real scan), few beyond 8 m.
    assert np.mean(r < 3.0) > 0.45 and np.mean(r > 8.0) < 0.08
    assert np.all(noise["label"] == LABEL_RAIN)
    # The sensor's integer reflectivity (0-110 for 0-100 %), at the low end: the authors' real rain
    # echoes have median 1, means 1.35-2.21; every detected drop is at least one step above noise.
    i = noise["intensity"]
    assert np.all(i == np.round(i)) and i.min() >= 1 and np.median(i) <= 2 and 1.0 <= i.mean() <= 3.0


def test_strongest_mode_loses_drops_in_front_of_bright_surfaces() -> None:
    scene = make_scene("hall")
    pose = Stationary().pose(0.0)
    counts = {}
    for mode in ("dual", "strongest", "last"):
        sensor = dataclasses.replace(load_sensor("vls128"), return_mode=mode)
        sim = FrameSimulator(sensor, scene)
        rng = np.random.default_rng(9)
        counts[mode] = np.mean([len(sim.frame(rng, 50.0, pose).noise) for _ in range(5)])
    # Inside the hall every beam ends on a surface: in last mode a drop survives only where that
    # surface is too dark (far, grazing, wet) to be detected, in strongest mode only where the drop
    # outshines it; dual keeps them all.
    assert 0 < counts["last"] < 0.5 * counts["dual"]
    assert 0 < counts["strongest"] < 0.5 * counts["dual"]


def test_raw_cloud_holds_labelled_rain_static_and_ego_points() -> None:
    sim = FrameSimulator(load_sensor("vls128"), make_scene("hall"),
                         raw=RawCloudOptions(mode="decimated", decimation=10))
    out = sim.frame(np.random.default_rng(4), 30.0, Stationary().pose(0.0))
    raw = out.raw
    assert raw is not None
    labels = set(np.unique(raw["label"]).tolist())
    # The wet car roof seen at grazing incidence (cos ~0.14) reflects below one reflectivity step:
    # the sensor may not see its own vehicle, which the label allows for.
    assert {LABEL_STATIC, LABEL_RAIN} <= labels <= {LABEL_STATIC, LABEL_RAIN, LABEL_EGO}
    rain = raw[raw["label"] == LABEL_RAIN]
    np.testing.assert_array_equal(np.sort(rain["x"]), np.sort(out.noise["x"]))
    static = raw[raw["label"] == LABEL_STATIC]
    # The hall is 48 m x 72 m x 18 m: static returns reach its walls and roof.
    r = np.sqrt(static["x"] ** 2 + static["y"] ** 2 + static["z"] ** 2)
    assert r.max() > 20.0 and static["intensity"].mean() > 10 * rain["intensity"].mean()


def test_far_floor_returns_thin_out_in_heavy_rain() -> None:
    sensor = load_sensor("vls128")
    sim = FrameSimulator(sensor, make_scene("road"), raw=RawCloudOptions(mode="decimated", decimation=4))
    pose = Stationary().pose(0.0)
    rng = np.random.default_rng(8)

    def far_ground(rate: float) -> int:
        raw = sim.frame(rng, rate, pose).raw
        assert raw is not None
        ground = raw[(raw["label"] == LABEL_STATIC) & (raw["z"] < -1.9)]
        return int(np.sum(np.hypot(ground["x"], ground["y"]) > 15.0))

    assert far_ground(0.0) > far_ground(50.0) > 0


def test_moving_platform_keeps_the_rain_in_the_sensor_frame() -> None:
    sim = FrameSimulator(load_sensor("vls128"), make_scene("hall"))
    traj = FigureOfEight()
    rng = np.random.default_rng(6)
    moving = [len(sim.frame(rng, 30.0, traj.pose(0.1 * k)).noise) for k in range(10)]
    parked = [len(sim.frame(rng, 30.0, Stationary().pose(0.0)).noise) for _ in range(10)]
    assert abs(np.mean(moving) - np.mean(parked)) < 0.15 * np.mean(parked)


def test_rain_point_profile_counts_the_points_of_the_frames_it_simulates() -> None:
    from rainfall_core.simulation.rain_stats import rain_point_profile

    sensor = load_sensor("vls128")
    (p15, p50) = rain_point_profile(sensor, [15.0, 50.0], frames=3, seed=4)
    # The same seed and frames, counted by hand.
    sim = FrameSimulator(sensor, make_scene("hall"))
    rng = np.random.default_rng(4)
    pose = Stationary().pose(0.0)
    frames = [sim.frame(rng, rate, pose).noise for rate in (15.0, 15.0, 15.0)]
    assert p15.box_counts[10.0] == pytest.approx(np.mean([len(crop(f, BOX)) for f in frames]))
    # Boxes nest, the histogram holds every point of the z range within its reach, rain grows with the rate.
    for p in (p15, p50):
        assert p.box_counts[10.0] <= p.box_counts[15.0] <= p.box_counts[20.0] <= p.per_frame.sum() + 1e-9
    assert p50.box_counts[10.0] > 3 * p15.box_counts[10.0]
