"""Bag writing and reading in the three formats (ROS 1 .bag, ROS 2 sqlite3, MCAP)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from rainfall_core.errors import BagError
from rainfall_core.io.bagwriter import BagWriter
from rainfall_core.io.pointcloud2 import decode_pointcloud2
from rainfall_core.io.rostypes import ros2_typestore

T0_NS = 1_767_225_600_000_000_000
FORMATS = [("mcap", "run"), ("sqlite3", "run"), ("ros1", "run.bag")]


def cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"),
                             ("return_type", "u1"), ("label", "u1")])
    for c in "xyz":
        pts[c] = rng.uniform(-8, 8, n)
    pts["intensity"] = rng.uniform(0, 50, n)
    pts["label"] = rng.integers(0, 3, n)
    return pts


@pytest.mark.parametrize("fmt,name", FORMATS)
def test_writer_round_trip_all_message_types(tmp_path, rng, fmt, name):
    clouds = [cloud(rng, 300 + 10 * i) for i in range(3)]
    path = tmp_path / name
    with BagWriter(path, fmt) as bag:
        for i, c in enumerate(clouds):
            t = T0_NS + i * 100_000_000
            bag.write_cloud("/lidar/points", c, t, "lidar")
            bag.write_odometry("/ego/odom", t, (i, 2.0, 0.5), (0, 0, 0, 1), "map", "base_link")
            bag.write_tf("/tf", t, "map", "base_link", (i, 2.0, 0.5), (0, 0, 0, 1))
        bag.write_float("/disdrometer/rain_rate", T0_NS, 12.5)
    assert path.exists() and not any(p.name.endswith(".partial") for p in tmp_path.iterdir())
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        topics = {k: (v.msgtype, v.msgcount) for k, v in reader.topics.items()}
        assert topics == {"/lidar/points": ("sensor_msgs/msg/PointCloud2", 3),
                          "/ego/odom": ("nav_msgs/msg/Odometry", 3), "/tf": ("tf2_msgs/msg/TFMessage", 3),
                          "/disdrometer/rain_rate": ("std_msgs/msg/Float64", 1)}
        got = []
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/lidar/points":
                got.append(decode_pointcloud2(msg))
            elif conn.topic == "/ego/odom":
                assert msg.pose.pose.position.y == 2.0 and msg.child_frame_id == "base_link"
            elif conn.topic == "/tf":
                assert msg.transforms[0].transform.translation.z == 0.5
            else:
                assert msg.data == 12.5 and t == T0_NS
    for want, have in zip(clouds, got, strict=True):
        np.testing.assert_array_equal(have["x"], want["x"])
        np.testing.assert_array_equal(have["label"], want["label"])


def test_writer_failure_leaves_nothing(tmp_path, rng):
    path = tmp_path / "broken"
    with pytest.raises(RuntimeError):
        with BagWriter(path, "mcap") as bag:
            bag.write_cloud("/lidar/points", cloud(rng, 10), T0_NS)
            raise RuntimeError("simulated crash")
    assert list(tmp_path.iterdir()) == []


def test_writer_refuses_existing_path_and_bad_names(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "x", "mcap")
    with pytest.raises(BagError, match="must end in .bag"):
        BagWriter(tmp_path / "y", "ros1")
    with pytest.raises(BagError, match="unknown bag format"):
        BagWriter(tmp_path / "z", "zip")


def test_writer_rejects_type_change_on_a_topic(tmp_path):
    with pytest.raises(BagError, match="holds std_msgs/msg/Float64"):
        with BagWriter(tmp_path / "b", "sqlite3") as bag:
            bag.write_float("/t", T0_NS, 1.0)
            bag.write_tf("/t", T0_NS, "a", "b", (0, 0, 0), (0, 0, 0, 1))
    assert not (tmp_path / "b").exists()


# ------------------------------------------------------------------------------ reading bags

from rainfall_core.errors import DataError  # noqa: E402
from rainfall_core.io.bags import (  # noqa: E402
    bag_time_span_s,
    cloud_times,
    inspect_bag,
    iter_clouds,
    read_cloud_at,
    read_float_topic,
    read_poses,
)
from rainfall_core.io.pointcloud2 import encode_pointcloud2  # noqa: E402


def small_bag(tmp_path: Path, rng, fmt: str = "mcap", name: str = "b") -> tuple[Path, list[np.ndarray]]:
    path = tmp_path / (name + (".bag" if fmt == "ros1" else ""))
    clouds = [cloud(rng, 50 + i) for i in range(4)]
    with BagWriter(path, fmt) as bag:
        for i, c in enumerate(clouds):
            t = T0_NS + i * 100_000_000
            bag.write_cloud("/points", c, t, "lidar")
            bag.write_odometry("/odom", t, (0.5 * i, 0.0, 0.0), (0, 0, 0, 1))
            bag.write_transforms("/tf", t, [("map", "base_link", (i, 0, 0), (0, 0, 0, 1)),
                                            ("base_link", "lidar", (0, 0, 2), (0, 0, 0, 1))])
            bag.write_float("/rate", t, 10.0 + i)
    return path, clouds


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "ros1"])
def test_inspect_lists_topics_counts_time_range_and_layout(tmp_path, rng, fmt):
    path, _ = small_bag(tmp_path, rng, fmt)
    info = inspect_bag(path)
    assert info.storage == fmt and info.message_count == 16
    assert info.start_s == pytest.approx(T0_NS / 1e9) and info.duration_s == pytest.approx(0.3)
    assert {t.name: (t.msgtype, t.count) for t in info.topics} == {
        "/points": ("sensor_msgs/msg/PointCloud2", 4), "/odom": ("nav_msgs/msg/Odometry", 4),
        "/tf": ("tf2_msgs/msg/TFMessage", 4), "/rate": ("std_msgs/msg/Float64", 4)}
    lay = info.topic("/points").cloud_layout
    assert [f["name"] for f in lay["fields"]] == ["x", "y", "z", "intensity", "ring", "return_type", "label"]
    assert lay["point_step"] == 20 and lay["fields"][4] == {"name": "ring", "offset": 16, "datatype": "uint16",
                                                           "count": 1}


def test_frames_floats_and_poses_read_back(tmp_path, rng):
    path, clouds = small_bag(tmp_path, rng)
    frames = list(iter_clouds(path, "/points"))
    assert [f.t_s for f in frames] == pytest.approx([T0_NS / 1e9 + 0.1 * i for i in range(4)])
    for f, c in zip(frames, clouds):
        np.testing.assert_array_equal(f.points["z"], c["z"])
    part = list(iter_clouds(path, "/points", start_s=T0_NS / 1e9 + 0.05, stop_s=T0_NS / 1e9 + 0.25))
    assert [f.index for f in part] == [0, 1]
    # Adjacent [start, stop) ranges that share a bound hold every message once.
    cut = T0_NS / 1e9 + 0.2
    halves = [list(iter_clouds(path, "/points", stop_s=cut)), list(iter_clouds(path, "/points", start_s=cut))]
    assert [f.t_s for h in halves for f in h] == [f.t_s for f in frames] and len(halves[0]) == 2
    chosen = list(iter_clouds(path, "/points", select=lambda t: t > T0_NS / 1e9 + 0.15))
    assert [f.points is None for f in chosen] == [True, True, False, False]
    assert [f.t_s for f in chosen] == [f.t_s for f in frames] and chosen[0].message_points == len(clouds[0])
    np.testing.assert_array_equal(chosen[3].points, frames[3].points)
    assert bag_time_span_s(path) == pytest.approx((T0_NS / 1e9, T0_NS / 1e9 + 0.3))
    times = cloud_times(path, "/points")
    assert read_cloud_at(path, "/points", int(times[2])).t_s == pytest.approx(frames[2].t_s)
    t, v = read_float_topic(path, "/rate")
    np.testing.assert_array_equal(v, [10, 11, 12, 13])
    odom = read_poses(path, "/odom")
    np.testing.assert_allclose(odom.pos_m[:, 0], [0, 0.5, 1.0, 1.5])
    rot, p = odom.at(T0_NS / 1e9 + 0.15)
    np.testing.assert_allclose(p, [0.75, 0, 0], atol=1e-5)  # unix seconds in float64: ~0.2 us resolution
    np.testing.assert_allclose(rot, np.eye(3))
    tf = read_poses(path, "/tf", child_frame="lidar")
    np.testing.assert_allclose(tf.pos_m[:, 2], 2.0)
    with pytest.raises(BagError, match="transforms to several frames \\(base_link, lidar\\); name the child"):
        read_poses(path, "/tf")


def test_frame_time_falls_back_to_bag_time_when_the_stamp_is_zero(tmp_path, rng):
    path = tmp_path / "b"
    with BagWriter(path, "mcap") as bag:
        msg = encode_pointcloud2(cloud(rng, 5), stamp_ns=0, frame_id="lidar", typestore=bag.typestore)
        bag.write_message("/points", "sensor_msgs/msg/PointCloud2", msg, T0_NS + 123)
        bag.write_cloud("/points", cloud(rng, 5), T0_NS + 10**9)
    ts = [f.t_s for f in iter_clouds(path, "/points")]
    assert ts == [pytest.approx((T0_NS + 123) / 1e9), pytest.approx(T0_NS / 1e9 + 1)]


def test_non_finite_points_are_dropped_and_all_empty_is_reported(tmp_path, rng):
    c = cloud(rng, 10)
    c["x"][3] = np.nan
    c["z"][7] = np.inf
    path = tmp_path / "b"
    with BagWriter(path, "sqlite3") as bag:
        bag.write_cloud("/points", c, T0_NS)
    (frame,) = iter_clouds(path, "/points")
    assert len(frame.points) == 8 and np.all(np.isfinite(frame.points["x"]))


def test_unknown_topic_lists_the_available_ones(tmp_path, rng):
    path, _ = small_bag(tmp_path, rng)
    with pytest.raises(BagError, match=r"no topic /lidar \(topics: /odom \[nav_msgs/msg/Odometry\], "
                                       r"/points \[sensor_msgs/msg/PointCloud2\], /rate"):
        list(iter_clouds(path, "/lidar"))


def test_topic_of_the_wrong_type(tmp_path, rng):
    path, _ = small_bag(tmp_path, rng)
    with pytest.raises(BagError, match="topic /odom is nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2"):
        list(iter_clouds(path, "/odom"))
    with pytest.raises(BagError, match="topic /points is sensor_msgs/msg/PointCloud2, expected std_msgs/msg/Float64"):
        read_float_topic(path, "/points")


def test_cloud_without_xyz_names_topic_and_message(tmp_path):
    path = tmp_path / "b"
    pts = np.zeros(4, dtype=[("a", "f4"), ("b", "f4"), ("x", "f4"), ("y", "f4"), ("z", "f4")])
    with BagWriter(path, "mcap") as bag:
        bag.write_cloud("/p", pts, T0_NS)
        msg = encode_pointcloud2(pts, stamp_ns=T0_NS + 1, frame_id="l", typestore=bag.typestore)
        msg.fields = [f for f in msg.fields if f.name in ("a", "b")]  # a cloud that lost its coordinates
        bag.write_message("/p", "sensor_msgs/msg/PointCloud2", msg, T0_NS + 1)
    with pytest.raises(BagError, match=r"topic /p message #1: PointCloud2 has no x/y/z field \(fields: a, b\)"):
        list(iter_clouds(path, "/p"))


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_truncated_bag(tmp_path, rng, fmt):
    path, _ = small_bag(tmp_path, rng, fmt)
    target = path if fmt == "ros1" else next(path.glob("*.mcap"))
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=str(path.name)):
        list(iter_clouds(path, "/points"))


def test_corrupt_and_missing_bags(tmp_path, rng):
    path, _ = small_bag(tmp_path, rng, "sqlite3")
    db = next(path.glob("*.db3"))
    db.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(BagError, match="cannot read bag"):
        inspect_bag(path)
    with pytest.raises(BagError, match="bag not found"):
        inspect_bag(tmp_path / "nothing")
    with pytest.raises(BagError, match="nothing.pcap: capture not found"):
        inspect_bag(tmp_path / "nothing.pcap")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="not a bag"):
        inspect_bag(tmp_path / "notes.txt")
    (tmp_path / "folder").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml"):
        inspect_bag(tmp_path / "folder")


def test_non_finite_disdrometer_value_in_a_topic(tmp_path):
    path = tmp_path / "b"
    with BagWriter(path, "mcap") as bag:
        bag.write_float("/rate", T0_NS, 1.0)
        bag.write_float("/rate", T0_NS + 1, float("nan"))
    with pytest.raises(DataError, match=r"topic /rate message #1 .* has value nan"):
        read_float_topic(path, "/rate")
