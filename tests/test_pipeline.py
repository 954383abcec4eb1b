"""The feature pipeline on small synthetic sessions written with rosbags."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from synthetic_session import Spec, write_session

import rainfall_core.pipeline as pipeline
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError, DataError
from rainfall_core.pipeline import (
    build_problem,
    feature_build,
    featurize,
    frame_table,
    noise_extraction,
    noise_frame,
    noise_frames,
)
from rainfall_core.pipeline import chunks as work_plan  # the stage module (a test below names its time chunks "chunks")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return write_session(tmp_path_factory.mktemp("sess") / "s")


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Two recordings: stationary and moving (1 m/s)."""
    return write_session(tmp_path_factory.mktemp("two") / "s", [Spec(), Spec(platform="moving", speed_mps=1.0)],
                         seed=11)


def cfg_of(session, tmp_path=None, **kw) -> DatasetConfig:
    cfg = DatasetConfig.from_session(session, **kw)
    return dataclasses.replace(cfg, cache_dir=tmp_path) if tmp_path is not None else cfg


def assert_same_problem(a, b) -> None:
    for name in ("X_train", "y_train", "X_val", "y_val", "t_train", "t_val"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.feature_names == b.feature_names
    np.testing.assert_array_equal(a.source_train, b.source_train)


def test_problem_shapes_names_and_targets(session):
    p = build_problem(cfg_of(session, cache=False), progress=False)
    assert p.feature_names == ("mean_count", "std_count", "mean_intensity", "std_intensity", "mean_range",
                               "std_range", "mean_mst", "std_mst")
    assert len(p.y_train) > 0 and len(p.y_val) > 0
    # Targets follow the segment rates (10 and 40 mm/h, 2 % noise); mean counts follow 4 points per mm/h.
    low = p.y_train < 25
    assert np.allclose(p.y_train[low], 10, rtol=0.05) and np.allclose(p.y_train[~low], 40, rtol=0.05)
    assert np.allclose(p.X_train[low, 0] / 40, 1, atol=0.15) and np.allclose(p.X_train[~low, 0] / 160, 1, atol=0.1)
    assert np.all(np.abs(p.X_train[:, 6] - 1) < 0.1)  # uniform rain: normalized MST ~ 1


def test_validation_windows_only_inside_validation_ranges_and_disjoint_from_training(session):
    cfg = cfg_of(session, duration_s=3.0)
    p = build_problem(cfg, progress=False)
    half = cfg.duration_s / 2
    ranges = [(v.start_s, v.end_s) for v in session.validation]
    for t in p.t_val:  # every frame of the window inside one validation range
        assert any(a - 1e-6 <= t - half + 0.1 and t + half - 0.1 <= b + 1e-6 for a, b in ranges)
    for t in p.t_train:  # no frame of a training window inside any validation range
        lo, hi = t - half + 0.1, t + half - 0.1
        assert not any(lo <= b and a <= hi for a, b in ranges)
    # Windows of 2 s, 1 s apart inside an 8 s range: 7 per segment (with frames on both range ends).
    assert len(build_problem(cfg_of(session), progress=False).y_val) == 2 * 7


def test_windows_carry_the_id_of_their_segment(session):
    p = build_problem(cfg_of(session, duration_s=3.0), progress=False)
    # Two segments (10 and 40 mm/h): one group each, shared by their training and validation windows.
    assert set(p.group_train) == set(p.group_val) and len(set(p.group_train)) == 2
    for g in set(p.group_train):
        rates = np.concatenate([p.y_train[p.group_train == g], p.y_val[p.group_val == g]])
        assert np.ptp(rates) < 0.2 * rates.mean()  # one set point per group


def test_frame_features_are_cached_and_shared_across_durations(session, tmp_path, monkeypatch):
    cfg = cfg_of(session, tmp_path, duration_s=2.0)
    first = build_problem(cfg, progress=False)
    assert len(list((tmp_path / "frames").glob("*.npz"))) == 1
    real = feature_build.compute_frame_features

    def fail(*a, **k):
        raise AssertionError("frame features recomputed")

    monkeypatch.setattr(feature_build, "compute_frame_features", fail)
    again = build_problem(cfg, progress=False)
    assert_same_problem(first, again)
    longer = build_problem(dataclasses.replace(cfg, duration_s=4.0), progress=False)  # windows only
    assert longer.X_train.shape[0] < first.X_train.shape[0]
    with pytest.raises(AssertionError, match="recomputed"):  # the problem's table holds only the kept frames
        frame_table(session, "run", cfg)
    with pytest.raises(AssertionError, match="recomputed"):  # another crop box is another table
        build_problem(cfg_of(session, tmp_path, crop_size_m=8.0), progress=False)
    monkeypatch.setattr(feature_build, "compute_frame_features", real)
    table = frame_table(session, "run", cfg)
    assert table.values.shape == (len(table.t_s), 4) and table.valid.sum() > 0
    monkeypatch.setattr(feature_build, "compute_frame_features", fail)
    assert_same_problem(first, build_problem(dataclasses.replace(cfg, cache_dir=tmp_path), progress=False))


def test_problem_featurizes_only_the_frames_with_ground_truth(session, tmp_path, monkeypatch):
    """A problem file needs the kept frames only; it equals the problem built from every frame."""
    seen: list[int] = []
    real = featurize.frame_features
    monkeypatch.setattr(featurize, "frame_features",
                        lambda points, *a, **k: seen.append(len(points)) or real(points, *a, **k))
    kept_only = build_problem(cfg_of(session, tmp_path / "a", duration_s=2.0), progress=False)
    n_kept = len(seen)
    table = frame_table(session, "run", cfg_of(session, tmp_path / "b", duration_s=2.0))  # every frame
    assert len(seen) - n_kept == len(table.t_s)
    assert n_kept == int(table.valid.sum()) < len(table.t_s)
    from_all = build_problem(cfg_of(session, tmp_path / "b", duration_s=2.0), progress=False)  # the full table
    assert len(seen) - n_kept == len(table.t_s)  # served from the cached table of every frame
    assert_same_problem(kept_only, from_all)


def test_time_chunks_cover_every_frame_once(session):
    from rainfall_core.io.bags import bag_time_span_s

    cfg = cfg_of(session, cache=False)
    rec = session.recording("run")
    whole = pipeline.compute_frame_features(session, "run", cfg)
    a, b = bag_time_span_s(rec.bag)
    cuts = pipeline.chunk_bounds([(a, b)], 5)
    assert len(cuts) == 4 and np.allclose(np.diff([a, *cuts, b]), (b - a) / 5)
    edges = [None, *cuts, None]
    chunks = [pipeline.featurize_chunk(session, "run", cfg, edges[i], edges[i + 1]) for i in range(5)]
    assert sum(c["messages"] for c in chunks) == len(whole["t_s"]) and min(c["messages"] for c in chunks) > 0
    joined = featurize.assemble(session, "run", cfg, chunks)
    for k in ("t_s", "values", "n_points"):
        np.testing.assert_array_equal(joined[k], whole[k])
    assert pipeline.chunk_bounds([(0, 10), (20, 30)], 4) == [5.0, 10.0, 25.0]
    assert pipeline.chunk_bounds([(0, 10)], 1) == []


@pytest.mark.parametrize("fmt", ["sqlite3", "ros1"])
def test_three_bag_formats_give_identical_features(tmp_path, fmt):
    ref = write_session(tmp_path / "mcap", Spec(fmt="mcap"), seed=3)
    other = write_session(tmp_path / fmt, Spec(fmt=fmt), seed=3)
    a = build_problem(cfg_of(ref, cache=False), progress=False)
    b = build_problem(cfg_of(other, cache=False), progress=False)
    assert_same_problem(a, b)


def test_noise_modes(two):
    none = frame_table(two, "run", cfg_of(two, noise="none", cache=False))
    label = frame_table(two, "run", cfg_of(two, noise="label", cache=False))
    np.testing.assert_array_equal(none.values, label.values)  # the noise topic is the label-1 points
    bg = frame_table(two, "run", cfg_of(two, noise="background", cache=False))
    assert np.allclose(bg.values[:, 0], none.values[:, 0], rtol=0.1, atol=2)  # a little rain lost in static voxels
    assert np.all(bg.values[:, 0] <= none.values[:, 0])
    moving_label = frame_table(two, "run2", cfg_of(two, noise="label", cache=False))
    moving_map = frame_table(two, "run2", cfg_of(two, noise="map", cache=False))
    assert np.allclose(moving_map.values[:, 0], moving_label.values[:, 0], rtol=0.1, atol=2)
    raw_count = frame_table(two, "run2", cfg_of(two, noise="label", rain_labels=[0, 1], cache=False)).values[:, 0]
    # The static structure the map removed (while the sensor is still near it: it drives away at 1 m/s).
    assert np.all(raw_count[:25] > moving_label.values[:25, 0] + 300)
    with pytest.raises(ConfigError, match="'background' needs a stationary platform; this recording is 'moving'"):
        frame_table(two, "run2", cfg_of(two, noise="background", cache=False))


def test_noise_frames_and_random_access(session):
    cfg = cfg_of(session, noise="label", cache=False)
    frames = noise_frames(session, "run", cfg)
    assert len(frames) == 400
    f = noise_frame(session, "run", cfg, 123)
    assert f.t_s == frames[123].t_s and f.index == 123
    np.testing.assert_array_equal(f.points, frames[123].points)
    assert np.all(cfg.box.mask(f.points)) and np.all(f.points["label"] == 1)
    with pytest.raises(DataError, match="has frames 0..399, not 400"):
        noise_frame(session, "run", cfg, 400)


def test_local_processes_and_dask_cluster_equal_serial(two, tmp_path):
    from distributed import Client, LocalCluster

    serial = build_problem(cfg_of(two, cache=False, workers=1), progress=False)
    assert set(serial.source_train) == {"run", "run2"}
    procs = build_problem(cfg_of(two, cache=False), progress=False, workers=2)
    assert_same_problem(serial, procs)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            dask_p = build_problem(cfg_of(two, cache=False), progress=False, scheduler=client)
            by_address = build_problem(cfg_of(two, cache=False), progress=False, scheduler=cluster.scheduler_address)
    assert_same_problem(serial, dask_p)
    assert_same_problem(serial, by_address)


def test_disdrometer_topic_gives_the_same_ground_truth_as_the_csv(tmp_path):
    a = write_session(tmp_path / "csv", Spec(), seed=5)
    b = write_session(tmp_path / "topic", Spec(disdro_in_bag=True), seed=5)
    ta = frame_table(a, "run", cfg_of(a, cache=False))
    tb = frame_table(b, "run", cfg_of(b, cache=False))
    np.testing.assert_allclose(ta.rate_mmh, tb.rate_mmh, rtol=1e-9)
    np.testing.assert_array_equal(ta.valid, tb.valid)


def test_no_time_overlap_with_the_lidar(tmp_path):
    s = write_session(tmp_path / "s", Spec(), csv_shift_s=86400.0)
    with pytest.raises(DataError, match=r"disdrometer.csv: no ground truth left|no time overlap"):
        build_problem(cfg_of(s, cache=False), progress=False)


def test_config_errors_name_the_key(session):
    with pytest.raises(ConfigError, match=r"unknown key\(s\) crop_sise_m"):
        DatasetConfig.from_session(session, crop_sise_m=10.0)
    with pytest.raises(ConfigError, match="duration_s = 0.3 s is not a whole number"):
        DatasetConfig.from_session(session, duration_s=0.3)
    with pytest.raises(ConfigError, match=r"unknown recording\(s\) nope \(known: run\)"):
        DatasetConfig.from_session(session, recordings=["nope"])
    with pytest.raises(ConfigError, match="'noise' must be one of"):
        DatasetConfig.from_session(session, noise="magic")
    with pytest.raises(ConfigError, match="unknown per-frame feature"):
        DatasetConfig.from_session(session, frame_features=["count", "colour"])
    cfg = DatasetConfig.load(session.root, crop_size_m=15.0, step_s=2.0, frame_features=["count", "median_intensity"])
    assert cfg.box.size_m == 15.0 and cfg.step_frames == 10 and cfg.frames_per_window == 10
    assert cfg.feature_names == ("mean_count", "std_count", "mean_median_intensity", "std_median_intensity")


def test_map_mode_without_a_map_file(tmp_path):
    s = write_session(tmp_path / "s", Spec())
    s = dataclasses.replace(s, map_file=None)
    with pytest.raises(ConfigError, match="noise mode 'map' needs a static map cloud"):
        frame_table(s, "run", cfg_of(s, noise="map", cache=False))


def test_the_sample_dataset_config_parses(tmp_path):
    import shutil

    src = Path(__file__).resolve().parents[1] / "sample_configs" / "dataset_example.toml"
    shutil.copy(src, tmp_path / "dataset.toml")
    (tmp_path / "bags" / "stationary").mkdir(parents=True)
    (tmp_path / "bags" / "moving.bag").write_bytes(b"")
    (tmp_path / "disdrometer.csv").write_text("time,rain_rate_mmh\n")
    cfg = DatasetConfig.load(tmp_path / "dataset.toml", duration_s=15.0)
    assert cfg.recordings == ("stationary", "moving") and cfg.frames_per_window == 150 and cfg.step_frames == 10
    assert cfg.box.size_m == 10.0 and cfg.noise.mode == "none" and cfg.frame_features == ("count", "intensity",
                                                                                             "range", "mst")
    assert len(cfg.session.segments) == 3 and len(cfg.session.validation) == 2


def test_a_topic_of_empty_clouds_is_reported(tmp_path):
    s = write_session(tmp_path / "s", Spec(rates_mmh=(0.0, 0.0)))
    with pytest.raises(Exception, match=r"topic /lidar/rain_noise: all 400 clouds are empty \(0 points\)"):
        frame_table(s, "run", cfg_of(s, cache=False))


def test_background_occupancy_in_time_chunks_equals_one_pass(two, monkeypatch):
    """The ``background`` mode's occupancy pass split over worker processes (counts add up)
    gives the model of one serial pass: the same static voxels and frame count."""
    cfg = cfg_of(two, noise="background", cache=False)
    rec = two.recording("run")
    serial = noise_extraction.background_model(two, rec, cfg, progress=False)
    monkeypatch.setattr(work_plan, "MIN_FRAMES_PER_CHUNK", 5)  # several chunks of this short recording
    parts = noise_extraction._occupancy_in_chunks(two, rec, cfg, 2, progress=False)
    assert len(parts) >= 4
    chunked = noise_extraction.background_model(two, rec, cfg, progress=False, workers=2)
    assert chunked.frames == serial.frames == sum(p["frames"] for p in parts)
    np.testing.assert_array_equal(chunked.static, serial.static)
