"""A small synthetic session written with rosbags, for the bag/feature pipeline tests.

Scene (world frame = map frame): a floor grid at z = -0.9 m and a wall grid at x = 4 m (label 0,
the same points every frame, so they are static), plus rain points uniform in the 10 m crop box
(label 1) and a few far points outside it. The noise topic holds only the rain points. The
sensor is at the origin (stationary) or moves along x at ``speed_mps`` (moving); the clouds are
in the sensor frame and the odometry gives the sensor pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rainfall_core.io.bagwriter import BagWriter
from rainfall_core.io.session import (
    DisdrometerSource,
    Recording,
    Segment,
    Session,
    Topics,
    load_session,
    write_session_manifest,
)

T0_S = 1_767_225_600.0
CLOUD_DTYPE = np.dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"),
                        ("return_type", "u1"), ("label", "u1")])


@dataclass(frozen=True)
class Spec:
    rates_mmh: tuple[float, ...] = (10.0, 40.0)
    segment_s: float = 40.0
    frame_rate_hz: float = 5.0
    disdro_hz: float = 1.0
    validation_s: float = 8.0
    fmt: str = "mcap"
    platform: str = "stationary"
    speed_mps: float = 0.0
    disdro_in_bag: bool = False


def static_world() -> np.ndarray:
    """(S, 3) static structure in the world frame."""
    g = np.arange(-6.0, 6.01, 0.5)
    fx, fy = np.meshgrid(g, g)
    floor = np.c_[fx.ravel(), fy.ravel(), np.full(fx.size, -0.9)]
    wy, wz = np.meshgrid(g, np.arange(-0.5, 3.6, 0.5))
    wall = np.c_[np.full(wy.size, 4.0), wy.ravel(), wz.ravel()]
    return np.vstack([floor, wall])


def rain_points(rng: np.random.Generator, rate: float) -> np.ndarray:
    n = int(rng.poisson(4.0 * rate))
    pts = np.zeros(n, CLOUD_DTYPE)
    pts["x"] = rng.uniform(-5, 5, n)
    pts["y"] = rng.uniform(-5, 5, n)
    pts["z"] = rng.uniform(-1, 4, n)
    pts["intensity"] = rng.uniform(0, 20, n) + 0.1 * rate
    pts["ring"] = rng.integers(0, 128, n)
    pts["label"] = 1
    return pts


def _write_bag(bag_path: Path, spec: Spec, rng: np.random.Generator, t0_s: float,
               disdro_t: np.ndarray, disdro_r: np.ndarray) -> None:
    static = static_world()
    far = np.array([[30.0, 0, 0], [0, -25.0, 1.0], [0, 0, 12.0]])
    dt = 1.0 / spec.frame_rate_hz
    n_seg = len(spec.rates_mmh)
    n_frames = int(round(n_seg * spec.segment_s * spec.frame_rate_hz))
    with BagWriter(bag_path, spec.fmt) as bag:
        k = 0
        for i in range(n_frames):
            t = t0_s + i * dt
            while spec.disdro_in_bag and k < len(disdro_t) and disdro_t[k] <= t:
                bag.write_float("/disdrometer/rain_rate", int(round(disdro_t[k] * 1e9)), float(disdro_r[k]))
                k += 1
            rate = spec.rates_mmh[min(int((t - t0_s) // spec.segment_s), n_seg - 1)]
            pose_x = spec.speed_mps * (t - t0_s)
            rain = rain_points(rng, rate)
            stat = np.zeros(len(static) + len(far), CLOUD_DTYPE)
            world = np.vstack([static, far + [pose_x, 0, 0]])
            stat["x"], stat["y"], stat["z"] = world[:, 0] - pose_x, world[:, 1], world[:, 2]
            stat["intensity"] = 50.0
            raw = np.concatenate([stat, rain])
            stamp = int(round(t * 1e9))
            bag.write_cloud("/lidar/points", raw, stamp, "base_link")
            bag.write_cloud("/lidar/rain_noise", rain, stamp, "base_link")
            bag.write_odometry("/ego/odom", stamp, (pose_x, 0.0, 0.0), (0, 0, 0, 1), "map", "base_link")


def write_session(root: Path, spec: Spec | list[Spec] = Spec(), seed: int = 7, *, name: str = "run",
                  csv_shift_s: float = 0.0) -> Session:
    """Write bag(s) + disdrometer.csv + session.toml under ``root``; return the loaded session.

    Several specs give several recordings (``run``, ``run2``, ...), one after the other in time.
    ``csv_shift_s`` shifts the disdrometer log (to test a log with no overlap).
    """
    specs = [spec] if isinstance(spec, Spec) else list(spec)
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    recordings, segments, validation = [], [], []
    all_t, all_r = [], []
    t0 = T0_S
    for j, sp in enumerate(specs):
        rec_name = name if j == 0 else f"{name}{j + 1}"
        n_seg = len(sp.rates_mmh)
        total_s = n_seg * sp.segment_s
        disdro_t = t0 + np.arange(0, total_s, 1.0 / sp.disdro_hz)
        seg_idx = np.minimum(((disdro_t - t0) // sp.segment_s).astype(int), n_seg - 1)
        disdro_r = np.asarray(sp.rates_mmh)[seg_idx] * (1 + 0.02 * rng.standard_normal(len(disdro_t)))
        bag_path = root / (f"{rec_name}.bag" if sp.fmt == "ros1" else rec_name)
        _write_bag(bag_path, sp, rng, t0, disdro_t, disdro_r)
        recordings.append(Recording(name=rec_name, bag=bag_path, platform=sp.platform))
        for s in range(n_seg):
            a, b = t0 + s * sp.segment_s, t0 + (s + 1) * sp.segment_s - 1e-3
            segments.append(Segment(recording=rec_name, start_s=a, end_s=b, name=f"{rec_name}-seg{s}",
                                    nominal_rate_mmh=sp.rates_mmh[s]))
            mid = 0.5 * (a + b)
            if sp.validation_s > 0:
                validation.append(Segment(recording=rec_name, start_s=mid - sp.validation_s / 2,
                                          end_s=mid + sp.validation_s / 2, name=f"{rec_name}-seg{s}-val"))
        all_t.append(disdro_t)
        all_r.append(disdro_r)
        t0 += total_s + 30.0
    np.save(root / "map.npy", static_world())
    lines = ["time,rain_rate_mmh"] + [f"{float(t) + csv_shift_s!r},{float(r)!r}"
                                      for t, r in zip(np.concatenate(all_t), np.concatenate(all_r))]
    (root / "disdrometer.csv").write_text("\n".join(lines) + "\n")
    in_bag = specs[0].disdro_in_bag
    session = Session(root=root, name="synthetic", sensor="test", frame_rate_hz=specs[0].frame_rate_hz,
                      topics=Topics(cloud="/lidar/points", noise="/lidar/rain_noise", odometry="/ego/odom",
                                    disdrometer="/disdrometer/rain_rate" if in_bag else None),
                      disdrometer=DisdrometerSource(csv=None if in_bag else root / "disdrometer.csv"),
                      recordings=tuple(recordings), segments=tuple(segments), validation=tuple(validation),
                      feature_defaults={"noise": "none", "duration_s": 2.0, "step_s": 1.0}, map_file=root / "map.npy")
    write_session_manifest(session)
    return load_session(root)


#: Offset of the CRC in an MCAP chunk record: opcode, record length, message start and end time,
#: uncompressed size (the MCAP specification; the tests read the file without the project's code).
MCAP_CHUNK_CRC_AT = 1 + 8 + 8 + 8 + 8


def strip_mcap_crcs(bag: Path) -> Path:
    """Zero every CRC of the MCAP file(s) of ``bag`` in place (each chunk's, the data section's,
    the summary's): the bag as rosbags and other writers without checksums leave it."""
    import struct

    from rosbags.rosbag2.storage_mcap import McapReader

    for mcap in sorted(bag.glob("*.mcap")) if bag.is_dir() else [bag]:
        reader = McapReader(mcap)
        reader.open()
        chunks = list(reader.chunks)
        reader.close()
        data = bytearray(mcap.read_bytes())
        for c in chunks:  # the chunk record: opcode, length, start and end time, uncompressed size, CRC
            data[c.chunk_start_offset + MCAP_CHUNK_CRC_AT:c.chunk_start_offset + MCAP_CHUNK_CRC_AT + 4] = bytes(4)
        footer = len(data) - 8 - 29  # opcode, length, summary start, summary offset start, CRC; magic
        summary_start = struct.unpack_from("<Q", data, footer + 9)[0]
        data_end = summary_start - 13  # the Data End record: opcode, length, CRC
        assert data[data_end] == 0x0F
        data[data_end + 9:data_end + 13] = bytes(4)
        data[footer + 25:footer + 29] = bytes(4)
        mcap.write_bytes(bytes(data))
    return bag


def flip_point_data(bag: Path, topic: str, *, messages: int = 3, n_bytes: int = 1024, mask: int = 0x40) -> list[int]:
    """XOR ``mask`` into (up to) ``n_bytes`` at the end of the point data of ``messages`` messages
    of ``topic`` spread over the MCAP bag ``bag`` (uncompressed chunks), in place: damage a
    reader without checksums decodes into wrong points. Returns the log times (ns) of the damaged
    messages."""
    import struct

    from rosbags.rosbag2.storage_mcap import McapReader

    from rainfall_core.io.rostypes import ros2_typestore

    mcap = next(bag.glob("*.mcap")) if bag.is_dir() else bag
    reader = McapReader(mcap)
    reader.open()
    try:
        cid = next(c for c, ch in reader.channels.items() if ch.topic == topic)
        bio = reader.bio
        assert bio is not None  # open
        entries = []  # (log time, file offset of the message record)
        for chunk in reader.chunks:
            if cid not in chunk.message_index_offsets:
                continue
            assert chunk.compression == "", "flip_point_data needs uncompressed chunks"
            # the chunk's records follow its CRC, the compression name (length, text) and the compressed size
            records = chunk.chunk_start_offset + MCAP_CHUNK_CRC_AT + 4 + 4 + len(chunk.compression) + 8
            bio.seek(chunk.message_index_offsets[cid] + 15)  # opcode, length, channel id, array length
            body = bio.read(16 * chunk.channel_count[cid])
            entries += [(t, records + off) for t, off in struct.iter_unpack("<QQ", body)]
    finally:
        reader.close()
    entries.sort()
    picked = [entries[int(k)] for k in np.linspace(len(entries) // 4, 3 * len(entries) // 4, messages)]
    data = bytearray(mcap.read_bytes())
    store = ros2_typestore()
    for _, at in picked:
        (length,) = struct.unpack_from("<Q", data, at + 1)
        end = at + 9 + length  # a message record: opcode, length, channel, sequence, log and publish time, CDR
        msg = store.deserialize_cdr(bytes(data[at + 9 + 22:end]), "sensor_msgs/msg/PointCloud2")
        n = min(n_bytes, len(msg.data))
        for b in range(end - 1 - n, end - 1):  # the point data, just before the last field (is_dense, 1 byte)
            data[b] ^= mask
    mcap.write_bytes(bytes(data))
    return [t for t, _ in picked]
