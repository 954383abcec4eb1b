"""Ouster packets: the metadata JSON (both layouts), the decoder held to the firmware manual's byte
layout and XYZ formula (written here independently, with struct and scalar maths), the
simulator's encoder round trip for every profile, and the checks and stream rules: garbage,
packets of another sensor, loss, reordering, frame ids."""

from __future__ import annotations

import json
import math
import struct
import types

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rainfall_core.errors import ConfigError
from rainfall_core.io import ouster as O
from rainfall_core.io.ouster_decoder import OusterDecoder, decode_stream

H, W = 16, 512
ALT = np.linspace(15.3, -15.1, H)
AZ = np.tile([3.1, 1.0, -1.0, -3.1], H // 4)
#: A sensor-like object of the simulator's interface (laser l = metadata row l).
SENSOR = types.SimpleNamespace(elevation_rad=np.radians(ALT), azimuth_offset_rad=-np.radians(AZ), azimuth_steps=W,
                               n_lasers=H, name="os1-16")


def real_like_metadata(profile: str, *, legacy_layout: bool = False) -> dict:
    """A metadata JSON object as a real OS1 writes it: beam offset 12.163 mm, the lidar frame turned
    by 180 deg and 36.18 mm above the sensor frame."""
    beams = {"beam_altitude_angles": ALT.tolist(), "beam_azimuth_angles": AZ.tolist(),
             "lidar_origin_to_beam_origin_mm": 12.163}
    l2s = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 36.18, 0, 0, 0, 1]
    fmt = {"columns_per_frame": W, "columns_per_packet": 16, "pixels_per_column": H, "column_window": [0, W - 1],
           "udp_profile_lidar": profile}
    if legacy_layout:
        return {**beams, "lidar_mode": f"{W}x10", "data_format": fmt, "prod_line": "OS-1-16", "prod_sn": "991913000010",
                "build_rev": "v2.1.2", "lidar_to_sensor_transform": l2s}
    return {"beam_intrinsics": beams, "lidar_data_format": fmt,
            "config_params": {"lidar_mode": f"{W}x10", "udp_port_lidar": 7502, "udp_profile_lidar": profile},
            "lidar_intrinsics": {"lidar_to_sensor_transform": l2s},
            "sensor_info": {"prod_line": "OS-1-16", "prod_sn": "991913000010", "build_rev": "v2.3.0",
                            "initialization_id": 5431287}}


def test_metadata_both_layouts():
    nested = O.parse_metadata(real_like_metadata("RNG19_RFL8_SIG16_NIR16"), "m.json")
    flat = O.parse_metadata(real_like_metadata("LEGACY", legacy_layout=True), "m.json")
    for m in (nested, flat):
        assert m.pixels_per_column == H and m.columns_per_frame == W and m.frame_rate_hz == 10.0
        assert m.beam_to_lidar[0, 3] == 12.163 and m.lidar_to_sensor[2, 3] == 36.18
        assert m.model == "OS-1-16" and m.sensor == "os1-16"
    assert nested.packet_bytes == 32 + 16 * (12 + 12 * H) + 32 and nested.init_id == 5431287
    assert flat.packet_bytes == 16 * (16 + 12 * H + 4) and flat.profile.name == "LEGACY"
    # the sizes the firmware manual gives for 64-beam sensors
    m64 = O.parse_metadata({**real_like_metadata("LEGACY"), "beam_intrinsics": {
        "beam_altitude_angles": list(range(64)), "beam_azimuth_angles": [0] * 64}, "lidar_data_format": {
        "columns_per_frame": 1024, "columns_per_packet": 16, "pixels_per_column": 64, "udp_profile_lidar": "LEGACY"}})
    assert m64.packet_bytes == 12608
    round_trip = O.parse_metadata(json.loads(json.dumps(O.metadata_dict(nested))), "x")
    assert round_trip.packet_bytes == nested.packet_bytes
    np.testing.assert_array_equal(round_trip.altitude_deg, nested.altitude_deg)


@pytest.mark.parametrize("edit,words", [
    (lambda d: d.pop("beam_intrinsics"), "beam_intrinsics"),
    (lambda d: d["beam_intrinsics"].update(beam_azimuth_angles=[0.0] * 3), "beam_azimuth_angles"),
    (lambda d: d["lidar_data_format"].update(udp_profile_lidar="FUSA_RNG15"), "udp_profile_lidar"),
    (lambda d: d["config_params"].update(lidar_mode="fast"), "lidar_mode"),
    (lambda d: d["lidar_data_format"].update(columns_per_packet=7), "multiple"),
    (lambda d: d["lidar_data_format"].update(column_window=[0, 99999]), "column_window"),
    (lambda d: d["beam_intrinsics"].update(beam_altitude_angles=["a"] * H), "beam_altitude_angles"),
])
def test_malformed_metadata_names_the_key(edit, words, tmp_path):
    d = real_like_metadata("RNG19_RFL8_SIG16_NIR16")
    edit(d)
    p = tmp_path / "meta.json"
    p.write_text(json.dumps(d))
    with pytest.raises(ConfigError) as exc:
        O.load_metadata(p)
    assert str(p) in str(exc.value) and words in str(exc.value)


def test_metadata_file_errors(tmp_path):
    for text, words in (("{", "not JSON"), ("[1]", "not a JSON object"), ('{"a": 1}', "not an Ouster")):
        p = tmp_path / "m.json"
        p.write_text(text)
        with pytest.raises(ConfigError, match=words):
            O.load_metadata(p)
    with pytest.raises(ConfigError, match="not found"):
        O.load_metadata(tmp_path / "missing.json")


# ---- the documented layout, independently -------------------------------------------------------

def documented_packet(profile: str, meta, frame_id: int, first_col: int, pixels: dict) -> bytes:
    """One packet built field by field from the firmware manual's layout. ``pixels``: {(col, row):
    [(range_mm, reflectivity), ...]} (one entry per return)."""
    cols = []
    for c in range(first_col, first_col + 16):
        ts = 1_700_000_000_000_000_000 + c * 97_656
        px = b""
        for row in range(H):
            ret = pixels.get((c, row), [(0, 0), (0, 0)])
            (r1, f1), (r2, f2) = (ret + [(0, 0)])[:2]
            if profile == "LEGACY":
                px += struct.pack("<IHHHH", r1 & 0xFFFFF, f1, 7, 9, 0)
            elif profile == "RNG19_RFL8_SIG16_NIR16":
                px += struct.pack("<IBBHHH", r1 & 0x7FFFF, f1, 0, 7, 9, 0)
            elif profile == "RNG19_RFL8_SIG16_NIR16_DUAL":  # range | refl << 24, range2 | refl2 << 24
                px += struct.pack("<IIHHHH", (r1 & 0x7FFFF) | f1 << 24, (r2 & 0x7FFFF) | f2 << 24, 7, 8, 9, 0)
            else:  # RNG15_RFL8_NIR8: range in 8 mm units in bits 0-14, reflectivity at byte 2
                px += struct.pack("<HBB", (r1 // 8) & 0x7FFF, f1, 3)
        if profile == "LEGACY":
            cols.append(struct.pack("<QHHI", ts, c, frame_id, c * (90112 // W)) + px + struct.pack("<I", 0xFFFFFFFF))
        else:
            cols.append(struct.pack("<QHH", ts, c, 1) + px)
    if profile == "LEGACY":
        return b"".join(cols)
    sn = 991913000010
    header = struct.pack("<HH", 1, frame_id) + (5431287).to_bytes(3, "little") + sn.to_bytes(5, "little") + bytes(20)
    return header + b"".join(cols) + bytes(32)


def documented_xyz(meta, col: int, row: int, range_mm: float) -> np.ndarray:
    """The firmware manual's range-to-XYZ, one pixel at a time (mm in, m out)."""
    n = meta.beam_to_lidar[0, 3]
    theta_e = 2 * math.pi * (1 - col / W)
    theta_a = -math.radians(AZ[row])
    phi = math.radians(ALT[row])
    x = (range_mm - n) * math.cos(theta_e + theta_a) * math.cos(phi) + n * math.cos(theta_e)
    y = (range_mm - n) * math.sin(theta_e + theta_a) * math.cos(phi) + n * math.sin(theta_e)
    z = (range_mm - n) * math.sin(phi)
    p = meta.lidar_to_sensor @ np.array([x, y, z, 1.0])
    return p[:3] * 1e-3


@pytest.mark.parametrize("profile", list(O.PROFILES))
def test_decoder_follows_the_documented_layout(profile):
    meta = O.parse_metadata(real_like_metadata(profile), "m.json")
    rng = np.random.default_rng(3)
    pixels = {}
    for _ in range(200):
        c, row = int(rng.integers(0, W)), int(rng.integers(0, H))
        r1 = int(rng.integers(400, 120_000)) // 8 * 8
        pixels[(c, row)] = [(r1, int(rng.integers(1, 250))), (r1 + 2000, int(rng.integers(1, 250)))]
    packets = [documented_packet(profile, meta, 42, p * 16, pixels) for p in range(W // 16)]
    assert all(O.check_packet(p, meta) is None for p in packets)
    frames = decode_stream(packets, meta)
    assert len(frames) == 1
    t, pts = frames[0]
    assert t == pytest.approx(1.7e9)  # unix time from the first column's timestamp
    ring = meta.ring
    expected = {}
    for (c, row), rets in pixels.items():
        for k, (r_mm, refl) in enumerate(rets[:meta.profile.returns]):
            expected[(int(ring[row]), k)] = expected.get((int(ring[row]), k), []) + [
                (documented_xyz(meta, c, row, r_mm), refl)]
    assert len(pts) == sum(len(v) for v in expected.values())
    for p in pts:
        cands = expected[(int(p["ring"]), 0 if p["return_type"] == O.RETURN_FIRST else 1)]
        d = [np.linalg.norm(xyz - np.array([p["x"], p["y"], p["z"]])) for xyz, _ in cands]
        j = int(np.argmin(d))
        assert d[j] < 5e-5 and cands[j][1] == p["intensity"]


def test_simulated_frames_round_trip_for_every_profile():
    """simulate-like points -> grid -> packets -> decode: the same points (range to 1 mm, 8 mm in
    the low-data-rate profile), the strongest echo of a pixel first, the second in the dual profile."""
    rng = np.random.default_rng(0)
    n = 4000
    laser, k, r = rng.integers(0, H, n), rng.integers(0, W, n), rng.uniform(0.5, 60, n)
    ang = 2 * np.pi * k / W + SENSOR.azimuth_offset_rad[laser]
    el = SENSOR.elevation_rad[laser]
    pts = np.zeros(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2")])
    pts["x"], pts["y"], pts["z"] = r * np.cos(el) * np.cos(ang), r * np.cos(el) * np.sin(ang), r * np.sin(el)
    pts["intensity"] = rng.integers(0, 200, n)
    pts["ring"] = np.argsort(np.argsort(ALT))[laser]
    for profile in O.PROFILES:
        meta = O.simulated_metadata(SENSOR, profile=profile)
        grid = O.frame_to_grid(pts, SENSOR, meta)
        assert grid.unplaced == 0
        packets, t = O.encode_frame(grid, meta, frame_id=9, frame_start_s=1.7e9)
        (t0, out), = decode_stream(list(packets), meta, t)
        assert t0 == pytest.approx(1.7e9)
        # the echoes a pixel holds, strongest first
        cell = k * H + laser
        order = np.lexsort((-pts["intensity"], cell))
        first = np.r_[True, np.diff(cell[order]) != 0]
        rank = np.arange(n) - np.maximum.accumulate(np.where(first, np.arange(n), 0))
        kept = order[rank < meta.profile.returns]
        assert len(out) == len(kept)
        tol = 4.1e-3 if profile == "RNG15_RFL8_NIR8" else 6e-4
        src = np.column_stack([pts["x"][kept], pts["y"][kept], pts["z"][kept]]).astype(float)
        got = np.column_stack([out["x"], out["y"], out["z"]]).astype(float)
        dist, nearest = cKDTree(src).query(got)
        assert dist.max() < tol * math.sqrt(3) and len(np.unique(nearest)) == len(kept), profile  # one to one
        np.testing.assert_array_equal(np.sort(out["intensity"]), np.sort(pts["intensity"][kept]))


# ---- checks and the stream --------------------------------------------------------------------

@pytest.fixture
def stream():
    meta = O.parse_metadata(real_like_metadata("RNG19_RFL8_SIG16_NIR16"), "meta.json")
    grid = O.OusterGrid(np.full((W, H, 1), 5000, np.uint32), np.full((W, H, 1), 9, np.uint16), 0)
    frames = [O.encode_frame(grid, meta, frame_id=f, frame_start_s=1.7e9 + 0.1 * f)[0] for f in range(3)]
    for pk in frames:  # the real sensor's identity (the encoder writes the metadata's)
        assert O.check_packet(bytes(pk[0]), meta) is None
    return meta, [[bytes(p) for p in pk] for pk in frames]


def test_refused_packets_say_why(stream):
    meta, frames = stream
    p = frames[0][3]
    assert "expected" in O.check_packet(p[:-1], meta) and "meta.json" in O.check_packet(p[:-1], meta)
    assert "Velodyne" in O.check_packet(bytes(1206), meta)
    other = bytearray(p)
    other[4:7] = (123).to_bytes(3, "little")
    assert "initialization id 123" in O.check_packet(bytes(other), meta)
    other = bytearray(p)
    other[7:12] = (992146000760).to_bytes(5, "little")
    assert "serial number 992146000760" in O.check_packet(bytes(other), meta)
    rng = np.random.default_rng(1)
    garbage = [rng.integers(0, 256, meta.packet_bytes, dtype=np.uint8).tobytes() for _ in range(500)]
    head = bytes(frames[0][0][:12])  # even with a valid header, random columns are refused
    garbage += [head + g[12:] for g in garbage[:500]]
    assert all(O.check_packet(g, meta) is not None for g in garbage)
    legacy = O.parse_metadata(real_like_metadata("LEGACY"), "m.json")
    assert all(O.check_packet(g[:legacy.packet_bytes], legacy) is not None
               for g in garbage if len(g) >= legacy.packet_bytes)


def test_stream_splits_frames_by_id_and_counts_loss(stream):
    meta, frames = stream
    packets = list(frames[0])
    del packets[5:7]                              # two lost in frame 0
    packets += frames[1][:-1]                     # frame 1's last packet lost: closed by frame 2
    packets += [frames[1][3]]                     # a late one of frame 1 (reordered)
    packets += frames[2][2:]                      # frame 2's first two lost
    dec = OusterDecoder(meta)
    out = [r for p in packets if (r := dec.feed(0.0, p)) is not None]
    assert len(out) == 3
    assert [len(f[1]) for f in out] == [(W - 32) * H, (W - 16) * H, (W - 32) * H]
    assert [f[0] for f in out] == pytest.approx([1.7e9, 1.7e9 + 0.1, 1.7e9 + 0.2 + 32 / (W * 10)], abs=1e-6)
    assert dec.stream.lost == 5 and dec.stream.reordered == 1 and dec.rejected == 0


def test_a_frame_id_jump_is_taken_only_when_it_holds(stream):
    meta, frames = stream
    dec = OusterDecoder(meta)
    for p in frames[0][:10]:
        dec.feed(0.0, p)
    stray = bytearray(frames[0][10])
    stray[2:4] = (777).to_bytes(2, "little")      # one packet with a wrong frame id: refused
    assert dec.feed(0.0, bytes(stray)) is None and "frame id 777" in dec.last_error
    rest = [r for p in frames[0][10:] if (r := dec.feed(0.0, p)) is not None]
    assert len(rest) == 1 and len(rest[0][1]) == W * H  # the frame is whole
    # a sensor restart: the new count holds, taken after RESYNC_PACKETS packets
    restarted = []
    for p in frames[1]:
        q = bytearray(p)
        q[2:4] = (500).to_bytes(2, "little")
        restarted.append(bytes(q))
    got = [r for p in restarted if (r := dec.feed(0.0, p)) is not None]
    assert len(got) == 1 and dec.stream.resyncs == 1


def test_metadata_of_another_sensor_is_named(stream):
    meta, frames = stream
    wrong = O.parse_metadata({**real_like_metadata("RNG19_RFL8_SIG16_NIR16"), "sensor_info": {
        "prod_line": "OS-1-16", "prod_sn": "122246000293", "initialization_id": 5431287}}, "other.json")
    dec = OusterDecoder(wrong)
    for p in frames[0]:
        dec.feed(0.0, p)
    assert dec.accepted == 0 and "serial number 991913000010" in dec.mismatch and "other.json" in dec.mismatch
    legacy = O.parse_metadata(real_like_metadata("LEGACY"), "legacy.json")
    dec = OusterDecoder(legacy)
    dec.feed(0.0, frames[0][0])
    assert "expected 3392" in dec.mismatch and "legacy.json" in dec.mismatch
