"""PointCloud2 decoding from the message's own layout, and encoding round trips."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rainfall_core.errors import BagError
from rainfall_core.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2
from rainfall_core.io.rostypes import ros1_typestore, ros2_typestore

TS = ros2_typestore()
PF = TS.types["sensor_msgs/msg/PointField"]
CODES = {"b": 1, "B": 2, "h": 3, "H": 4, "i": 5, "I": 6, "f": 7, "d": 8}


def hand_built(points: list[dict], fields: list[tuple[str, int, str]], *, point_step: int,
               big_endian: bool = False, height: int = 1, row_step: int | None = None):
    """A PointCloud2 whose bytes are packed with ``struct`` point by point (independent of the codec)."""
    bo = ">" if big_endian else "<"
    width = len(points) // height
    row_step = width * point_step if row_step is None else row_step
    buf = bytearray(height * row_step)
    for i, p in enumerate(points):
        r, c = divmod(i, width)
        base = r * row_step + c * point_step
        for name, off, ch in fields:
            struct.pack_into(bo + ch, buf, base + off, p[name])
    msg_fields = [PF(name=n, offset=o, datatype=CODES[ch], count=1) for n, o, ch in fields]
    return TS.types["sensor_msgs/msg/PointCloud2"](
        header=TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](sec=5, nanosec=0),
                                               frame_id="lidar"),
        height=height, width=width, fields=msg_fields, is_bigendian=big_endian, point_step=point_step,
        row_step=row_step, data=np.frombuffer(bytes(buf), dtype=np.uint8), is_dense=False)


def sample_points(n: int, rng: np.random.Generator) -> list[dict]:
    return [{"x": float(rng.uniform(-5, 5)), "y": float(rng.uniform(-5, 5)), "z": float(rng.uniform(-1, 3)),
             "intensity": float(rng.uniform(0, 255)), "ring": int(rng.integers(0, 128)),
             "return_type": int(rng.integers(0, 4)), "label": int(rng.integers(0, 3))} for _ in range(n)]


def check(out: np.ndarray, pts: list[dict], names: tuple[str, ...]) -> None:
    assert len(out) == len(pts)
    for name in names:
        want = np.array([p[name] for p in pts])
        np.testing.assert_allclose(out[name].astype(np.float64), want, rtol=1e-6, atol=1e-5)


def test_padded_layout_with_velodyne_style_fields(rng):
    pts = sample_points(37, rng)
    # x y z at 0/4/8, 4 bytes gap, intensity at 16, ring at 20, 2 bytes padding after: point_step 32.
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f"), ("intensity", 16, "f"), ("ring", 20, "H"),
              ("return_type", 22, "B"), ("label", 24, "I")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=32))
    check(out, pts, ("x", "y", "z", "intensity", "ring", "return_type", "label"))
    assert out.dtype["x"] == np.float32 and out.dtype["ring"] == np.uint16


def test_big_endian(rng):
    pts = sample_points(20, rng)
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f"), ("intensity", 12, "f"), ("ring", 16, "H")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=18, big_endian=True))
    check(out, pts, ("x", "y", "z", "intensity", "ring"))


def test_float64_coordinates_and_no_intensity(rng):
    pts = sample_points(15, rng)
    fields = [("x", 0, "d"), ("y", 8, "d"), ("z", 16, "d")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=24))
    assert out.dtype["x"] == np.float64
    check(out, pts, ("x", "y", "z"))
    assert np.all(out["intensity"] == 0)
    assert "ring" not in out.dtype.names and "label" not in out.dtype.names


def test_organized_cloud_with_row_padding(rng):
    pts = sample_points(24, rng)
    for p in pts:
        p["intensity"] = int(p["intensity"])  # stored as uint8 here
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f"), ("intensity", 12, "B")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=16, height=4, row_step=6 * 16 + 10))
    check(out, pts, ("x", "y", "z", "intensity"))


def test_non_finite_points_dropped(rng):
    pts = sample_points(10, rng)
    pts[2]["x"] = float("nan")
    pts[5]["z"] = float("inf")
    pts[7]["y"] = float("-inf")
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f"), ("intensity", 12, "f")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=16))
    kept = [p for i, p in enumerate(pts) if i not in (2, 5, 7)]
    check(out, kept, ("x", "y", "z", "intensity"))


def test_bounds_crop_during_decoding(rng):
    pts = sample_points(200, rng)
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f"), ("intensity", 12, "f")]
    out = decode_pointcloud2(hand_built(pts, fields, point_step=16), bounds=((-2, -2, 0), (2, 2, 1)))
    x32 = lambda v: float(np.float32(v))  # noqa: E731  (compare in the stored precision)
    kept = [p for p in pts if -2 <= x32(p["x"]) <= 2 and -2 <= x32(p["y"]) <= 2 and 0 <= x32(p["z"]) <= 1]
    assert 0 < len(kept) < len(pts)
    check(out, kept, ("x", "y", "z"))


def test_cloud_without_xyz_names_the_fields():
    pts = [{"a": 1.0, "b": 2.0}]
    msg = hand_built(pts, [("a", 0, "f"), ("b", 4, "f")], point_step=8)
    with pytest.raises(BagError, match=r"no x/y/z field \(fields: a, b\)"):
        decode_pointcloud2(msg, where="run.bag topic /c")


def test_truncated_data_is_reported(rng):
    pts = sample_points(10, rng)
    fields = [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f")]
    msg = hand_built(pts, fields, point_step=12)
    msg.data = msg.data[:-5]
    with pytest.raises(BagError, match="truncated"):
        decode_pointcloud2(msg, where="bag topic /p")


def test_field_beyond_point_step_is_reported():
    msg = hand_built([{"x": 1.0, "y": 1.0, "z": 1.0}], [("x", 0, "f"), ("y", 4, "f"), ("z", 8, "f")], point_step=12)
    msg.fields[2] = PF(name="z", offset=10, datatype=7, count=1)
    with pytest.raises(BagError, match="does not fit in point_step 12"):
        decode_pointcloud2(msg)


def test_empty_cloud_decodes_to_zero_points():
    msg = encode_pointcloud2(np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")]), stamp_ns=0, frame_id="l")
    out = decode_pointcloud2(msg)
    assert len(out) == 0 and "intensity" in out.dtype.names


@pytest.mark.parametrize("big_endian", [False, True])
@pytest.mark.parametrize("store", ["ros2", "ros1"])
def test_encode_decode_round_trip_through_serialization(rng, big_endian, store):
    n = 5000
    pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"),
                             ("return_type", "u1"), ("label", "u1")])
    for c in "xyz":
        pts[c] = rng.uniform(-20, 20, n)
    pts["intensity"] = rng.uniform(0, 100, n)
    pts["ring"] = rng.integers(0, 128, n)
    pts["label"] = rng.integers(0, 3, n)
    ts = ros2_typestore() if store == "ros2" else ros1_typestore()
    msg = encode_pointcloud2(pts, stamp_ns=1_767_225_600_123_456_789, frame_id="lidar", typestore=ts,
                             big_endian=big_endian, point_step=24, row_padding=0)
    if store == "ros2":
        msg = ts.deserialize_cdr(ts.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
    else:
        msg = ts.deserialize_ros1(ts.serialize_ros1(msg, msg.__msgtype__), msg.__msgtype__)
    assert msg.header.stamp.sec == 1_767_225_600 and msg.header.stamp.nanosec == 123_456_789
    assert msg.point_step == 24 and bool(msg.is_bigendian) == big_endian
    out = decode_pointcloud2(msg)
    for name in pts.dtype.names:
        np.testing.assert_array_equal(out[name], pts[name].astype(out.dtype[name]))
