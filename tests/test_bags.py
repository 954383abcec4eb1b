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
