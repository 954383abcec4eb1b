"""``sensor_msgs/PointCloud2`` <-> numpy, vectorized in both directions.

Decoding reads the message's own layout: ``fields`` (name, offset, datatype, count),
``point_step``, ``row_step``, ``height``/``width`` and ``is_bigendian``. The byte buffer is viewed
through a numpy structured dtype built from that layout (no per-point Python loop, no copy of the
raw buffer), so padding between fields, padding at the end of a point or a row, big-endian data,
float64 coordinates and missing optional fields all decode the same way.

The decoded cloud is a packed numpy structured array (P,) with the fields

==============  ===============  ==================================================
``x y z``       float32/float64  metres in the message's frame; float64 if the message
                                 stores float64 coordinates, else float32
``intensity``   float32          0 when the message has no ``intensity`` field
``ring``        uint16           only if the message has it (laser/channel index)
``return_type`` uint8            only if the message has it
``label``       int32            only if the message has it (per-point class)
==============  ===============  ==================================================

Points whose x, y or z is not finite (NaN/inf: "no return" in organized clouds) are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from rainfall_core.errors import BagError

# sensor_msgs/PointField datatype codes -> numpy type character and size.
POINTFIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8), 2: np.dtype(np.uint8), 3: np.dtype(np.int16), 4: np.dtype(np.uint16),
    5: np.dtype(np.int32), 6: np.dtype(np.uint32), 7: np.dtype(np.float32), 8: np.dtype(np.float64),
}
_NUMPY_TO_POINTFIELD: dict[str, int] = {dt.str[1:]: code for code, dt in POINTFIELD_DTYPES.items()}

#: Output dtype of the optional fields, keyed by field name in the message.
OPTIONAL_FIELDS: dict[str, np.dtype] = {
    "ring": np.dtype(np.uint16),
    "return_type": np.dtype(np.uint8),
    "label": np.dtype(np.int32),
}

Bounds = tuple[Sequence[float], Sequence[float]]


def cloud_dtype(*, float64: bool = False, ring: bool = False, return_type: bool = False,
                label: bool = False) -> np.dtype:
    """The packed structured dtype of decoded clouds with the given optional fields."""
    coord = np.float64 if float64 else np.float32
    fields: list[tuple[str, Any]] = [("x", coord), ("y", coord), ("z", coord), ("intensity", np.float32)]
    for name, present in (("ring", ring), ("return_type", return_type), ("label", label)):
        if present:
            fields.append((name, OPTIONAL_FIELDS[name]))
    return np.dtype(fields)


def empty_cloud(*, float64: bool = False) -> np.ndarray:
    """A cloud of zero points (x y z intensity)."""
    return np.zeros(0, dtype=cloud_dtype(float64=float64))


def _layout_dtype(msg: Any, where: str) -> np.dtype:
    """The structured dtype of one point as laid out in ``msg`` (itemsize = point_step)."""
    names, formats, offsets = [], [], []
    bo: Literal[">", "<"] = ">" if bool(msg.is_bigendian) else "<"
    point_step = int(msg.point_step)
    for f in msg.fields:
        if not isinstance(f.name, str):
            raise BagError(f"{where}: PointCloud2 field name {f.name!r} is not text")
        code = int(f.datatype)
        if code not in POINTFIELD_DTYPES:
            raise BagError(f"{where}: PointCloud2 field '{f.name}' has unknown datatype {code}")
        count = max(int(f.count), 1)
        base = POINTFIELD_DTYPES[code].newbyteorder(bo)
        size = base.itemsize * count
        if int(f.offset) < 0 or int(f.offset) + size > point_step:
            raise BagError(f"{where}: PointCloud2 field '{f.name}' (offset {f.offset}, {size} bytes) "
                           f"does not fit in point_step {point_step}")
        if f.name in names:
            continue  # duplicated names: the first one wins, as in the ROS tools
        names.append(f.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except (ValueError, TypeError) as exc:  # e.g. an empty field name
        raise BagError(f"{where}: PointCloud2 fields cannot be laid out ({exc})") from None


def _raw_points(msg: Any, where: str) -> np.ndarray:
    """A (height*width,) view of the message buffer through its own point layout."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    for name, value in (("height", height), ("width", width), ("point_step", point_step), ("row_step", row_step)):
        if value < 0:  # uint32 in the message definition: only a hand-built message gets here
            raise BagError(f"{where}: PointCloud2 {name} is {value}")
    layout = _layout_dtype(msg, where)
    n = height * width
    if n == 0:
        return np.zeros(0, dtype=layout)
    if point_step <= 0:
        raise BagError(f"{where}: PointCloud2 point_step is {point_step}")
    if row_step < width * point_step:
        raise BagError(f"{where}: PointCloud2 row_step {row_step} < width {width} x point_step {point_step}")
    data = np.asarray(msg.data)
    if data.dtype != np.uint8:
        try:
            data = np.frombuffer(bytes(data.astype(np.int64).tolist()), dtype=np.uint8)
        except (ValueError, TypeError, OverflowError):
            raise BagError(f"{where}: PointCloud2 data is not a byte buffer (dtype {data.dtype})") from None
    need = (height - 1) * row_step + width * point_step
    if data.size < need:
        raise BagError(f"{where}: PointCloud2 data has {data.size} bytes, the layout needs {need} "
                       f"(height {height}, width {width}, row_step {row_step}, point_step {point_step}); "
                       "truncated message?")
    if height == 1 or row_step == width * point_step:
        return np.ndarray(shape=(n,), dtype=layout, buffer=data, offset=0, strides=(point_step,))
    # Rows padded beyond width*point_step: a 2-D strided view, then one copy to flatten.
    rows = np.ndarray(shape=(height, width), dtype=layout, buffer=data, offset=0,
                      strides=(row_step, point_step))
    return rows.reshape(-1)


def field_layout(msg: Any) -> list[dict[str, Any]]:
    """The message's fields as plain dicts (name, offset, datatype name, count), for display."""
    names = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32", 7: "float32", 8: "float64"}
    return [{"name": f.name, "offset": int(f.offset), "datatype": names.get(int(f.datatype), f"?{f.datatype}"),
             "count": int(f.count)} for f in msg.fields]


def decode_pointcloud2(msg: Any, *, where: str = "PointCloud2", bounds: Bounds | None = None,
                       label_field: str = "label") -> np.ndarray:
    """Decode a ``sensor_msgs/PointCloud2`` message to a packed structured array (P,).

    Args:
        msg: a deserialized PointCloud2 (rosbags message object, ROS 1 or ROS 2).
        where: how to name the message in errors (e.g. ``"bag.mcap topic /points @ 12.3 s"``).
        bounds: optional ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` in metres: only points inside
            the closed box are kept. Cropping here, before the output is gathered, is what makes
            decode + crop of a 230k-point cloud cheap.
        label_field: name of the per-point class field in the message (output name ``label``).

    Returns:
        Structured array, see the module docstring. Non-finite points are dropped.

    Raises:
        BagError: no x/y/z field, unknown datatype, truncated data, inconsistent steps, a field
            that does not fit in the point; anything else a malformed message makes numpy raise
            is turned into a BagError too (naming ``where``).
    """
    try:
        return _decode(msg, where, bounds, label_field)
    except (ValueError, TypeError, IndexError, OverflowError, AttributeError) as exc:
        # Every known malformation is checked above with its own message; this keeps any other
        # a message naming the bag, topic and message instead of a traceback.
        raise BagError(f"{where}: PointCloud2 cannot be decoded ({type(exc).__name__}: {exc})") from None


def _decode(msg: Any, where: str, bounds: Bounds | None, label_field: str) -> np.ndarray:
    raw = _raw_points(msg, where)
    present = raw.dtype.names or ()
    missing = [c for c in ("x", "y", "z") if c not in present]
    if missing:
        raise BagError(f"{where}: PointCloud2 has no {'/'.join(missing)} field "
                       f"(fields: {', '.join(present) or 'none'})")
    # count > 1 on a field: the first element (each field on its own: counts may differ)
    xs, ys, zs = _first(raw["x"]), _first(raw["y"]), _first(raw["z"])
    f64 = any(_fields(raw.dtype)[c][0].base.itemsize == 8 for c in ("x", "y", "z"))
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(xs) & np.isfinite(ys) & np.isfinite(zs)
        if bounds is not None:
            lo, hi = bounds
            keep &= (xs >= lo[0]) & (xs <= hi[0]) & (ys >= lo[1]) & (ys <= hi[1]) & (zs >= lo[2]) & (zs <= hi[2])
    idx = np.flatnonzero(keep)
    has = {"ring": "ring" in present, "return_type": "return_type" in present, "label": label_field in present}
    out = np.empty(idx.size, dtype=cloud_dtype(float64=f64, **has))
    out["x"], out["y"], out["z"] = xs[idx], ys[idx], zs[idx]
    out["intensity"] = _first(raw["intensity"])[idx] if "intensity" in present else 0.0
    for name in ("ring", "return_type"):
        if has[name]:
            out[name] = _first(raw[name])[idx]
    if has["label"]:
        out["label"] = _first(raw[label_field])[idx]
    return out


def _fields(dtype: np.dtype) -> Mapping[str, Any]:
    """``dtype.fields`` of a structured dtype (empty for a plain one)."""
    return dtype.fields or {}


def _first(a: np.ndarray) -> np.ndarray:
    """(P,) of a field's values: the first element of each point's array when count > 1."""
    return a if a.ndim == 1 else a[:, 0]


def _as_structured(points: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
    """A packed structured array from a structured array or a dict of equal-length columns."""
    if isinstance(points, np.ndarray) and points.dtype.names:
        return points
    if isinstance(points, Mapping):
        cols = {k: np.asarray(v) for k, v in points.items()}
        lengths = {len(v) for v in cols.values()}
        if len(lengths) > 1:
            raise ValueError(f"columns have different lengths: { {k: len(v) for k, v in cols.items()} }")
        n = lengths.pop() if lengths else 0
        out = np.empty(n, dtype=[(k, v.dtype) for k, v in cols.items()])
        for k, v in cols.items():
            out[k] = v
        return out
    arr = np.asarray(points)
    if arr.ndim == 2 and arr.shape[1] in (3, 4):
        names = ["x", "y", "z", "intensity"][: arr.shape[1]]
        return _as_structured({n: arr[:, i].astype(np.float32) for i, n in enumerate(names)})
    raise ValueError("points must be a structured array, a dict of columns or an (P, 3|4) array")


def encode_pointcloud2(points: np.ndarray | Mapping[str, np.ndarray], *, stamp_ns: int, frame_id: str,
                       typestore: Any = None, big_endian: bool = False, point_step: int | None = None,
                       row_padding: int = 0, height: int = 1) -> Any:
    """Build a ``sensor_msgs/msg/PointCloud2`` from points, in one vectorized copy.

    Args:
        points: structured array (P,) (fields written in dtype order; x, y, z must be float32 or
            float64), a dict of columns, or a (P, 3|4) array (x y z [intensity] as float32).
        stamp_ns: header stamp, integer nanoseconds since the unix epoch.
        frame_id: header frame.
        typestore: rosbags typestore whose message classes to use (ROS 2 Humble by default;
            pass the ROS 1 Noetic store for ROS 1 bags: their Header has a ``seq``).
        big_endian: store the data big-endian (``is_bigendian = True``).
        point_step: bytes per point; larger than the packed size adds trailing padding.
        row_padding: extra bytes at the end of each row (row_step = width*point_step + padding).
        height: number of rows (organized cloud); P must be divisible by it.

    Returns:
        The message object (serialize it with the same typestore).
    """
    from rainfall_core.io.rostypes import ros2_typestore

    ts = typestore if typestore is not None else ros2_typestore()
    arr = _as_structured(points)
    for c in ("x", "y", "z"):
        if c not in (arr.dtype.names or ()):
            raise ValueError(f"points have no '{c}' field")
    bo: Literal[">", "<"] = ">" if big_endian else "<"
    names = list(arr.dtype.names or ())
    packed_fields, pf_codes = [], []
    for name in names:
        base = _fields(arr.dtype)[name][0]
        if base.kind == "b":
            base = np.dtype(np.uint8)
        key = base.base.str[1:]
        if key not in _NUMPY_TO_POINTFIELD:
            raise ValueError(f"field '{name}' has dtype {base} that PointCloud2 cannot store")
        packed_fields.append((name, base.base.newbyteorder(bo)))
        pf_codes.append(_NUMPY_TO_POINTFIELD[key])
    packed = np.dtype(packed_fields)
    step = packed.itemsize if point_step is None else int(point_step)
    if step < packed.itemsize:
        raise ValueError(f"point_step {step} < packed point size {packed.itemsize}")
    layout = np.dtype({"names": names, "formats": [f[1] for f in packed_fields],
                       "offsets": [_fields(packed)[n][1] for n in names], "itemsize": step})
    n = len(arr)
    if height < 1 or n % height:
        raise ValueError(f"{n} points cannot be arranged in {height} rows")
    width = n // height
    row_step = width * step + int(row_padding)
    buf = np.zeros(height * row_step, dtype=np.uint8)
    if n:
        view = np.ndarray(shape=(height, width), dtype=layout, buffer=buf, strides=(row_step, step))
        flat = arr.reshape(height, width)
        for name in names:  # one vectorized copy per field (with byte swapping if asked)
            view[name] = flat[name]
    PointField = ts.types["sensor_msgs/msg/PointField"]
    PointCloud2 = ts.types["sensor_msgs/msg/PointCloud2"]
    fields = [PointField(name=name, offset=int(_fields(packed)[name][1]), datatype=code, count=1)
              for name, code in zip(names, pf_codes)]
    return PointCloud2(header=make_header(ts, stamp_ns, frame_id), height=height, width=width, fields=fields,
                       is_bigendian=bool(big_endian), point_step=step, row_step=row_step, data=buf,
                       is_dense=bool(n == 0 or _all_finite(arr)))


def _all_finite(arr: np.ndarray) -> bool:
    return bool(np.isfinite(arr["x"]).all() and np.isfinite(arr["y"]).all() and np.isfinite(arr["z"]).all())


def make_header(typestore: Any, stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/msg/Header`` for either ROS version (ROS 1's has ``seq``)."""
    Time = typestore.types["builtin_interfaces/msg/Time"]
    Header = typestore.types["std_msgs/msg/Header"]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = Time(sec=sec, nanosec=nsec)
    if "seq" in Header.__dataclass_fields__:
        return Header(seq=0, stamp=stamp, frame_id=frame_id)
    return Header(stamp=stamp, frame_id=frame_id)


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
