"""Simulated frame -> Velodyne packets -> velodyne-decoder -> the same points (format resolution)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rainfall_core.errors import ConfigError
from rainfall_core.io.packet_decoder import decode_packets
from rainfall_core.io.velodyne import (
    PACKET_BYTES,
    ColumnGrid,
    check_packet,
    encode_grid,
    format_for_sensor,
    frame_to_grid,
    hour_start_from_position,
    packet_format,
    position_packet,
    sensor_calibration,
)
from rainfall_core.simulation import load_sensor
from rainfall_core.simulation.frame import FrameSimulator, RawCloudOptions
from rainfall_core.simulation.scene import make_scene
from rainfall_core.simulation.trajectory import Stationary

T0 = 1772582400.0


def _frame(name: str, mode: str, rate: float = 40.0, steps: int | None = None):
    sensor = load_sensor(name)
    sensor = dataclasses.replace(sensor, return_mode=mode, azimuth_steps=steps or sensor.azimuth_steps)
    sim = FrameSimulator(sensor, make_scene("hall"), raw=RawCloudOptions(mode="full"))
    return sensor, sim.frame(np.random.default_rng(3), rate, Stationary().pose(0.0)).raw


def _keyed(points, sensor, angle):
    """(slot, ring, return type) key of each point from its angle with the laser offset removed."""
    laser = np.argsort(sensor.elevation_rad, kind="stable")[points["ring"].astype(int)]
    col = np.rint((angle - sensor.azimuth_offset_rad[laser]) * sensor.azimuth_steps / (2 * np.pi)).astype(int)
    slot = (-col) % sensor.azimuth_steps
    beam = slot * 256 + points["ring"].astype(int)
    rt = points["return_type"].astype(int)
    # A second-strongest echo travels in the strongest block, so the beam's strongest-and-last
    # echo is left alone in the last block and decodes as a last return.
    second = np.isin(beam, beam[rt == 4])
    rt = np.where(rt == 4, 1, np.where((rt == 3) & second, 2, rt))
    return slot, beam * 8 + rt, laser


@pytest.mark.parametrize("name,mode", [("vls128", "dual"), ("vls128", "strongest"), ("vlp32c", "dual"),
                                       ("vlp32c", "last")])
def test_round_trip_within_format_resolution(name, mode):
    sensor, pts = _frame(name, mode)
    fmt = format_for_sensor(sensor)
    grid = frame_to_grid(pts, sensor, fmt, mode)
    assert grid.unplaced == 0
    packets, times = encode_grid(grid, fmt, mode, frame_start_s=T0, frame_rate_hz=sensor.frame_rate_hz)
    assert packets.dtype.itemsize == PACKET_BYTES
    assert len(packets) == sensor.azimuth_steps // fmt.columns_per_packet(mode)
    assert all(check_packet(p.tobytes(), fmt) is None for p in packets[:5])
    revs = decode_packets(packets, fmt, times, calibration=sensor_calibration(sensor))
    dec = np.concatenate([c for _, c in revs])
    assert len(dec) == len(pts)
    omega = 2 * np.pi * sensor.frame_rate_hz
    delay = fmt.firing_delay_s()
    a_sim = np.arctan2(pts["y"], pts["x"]).astype(float)
    a_dec = np.arctan2(dec["y"], dec["x"]).astype(float)
    laser_dec = np.argsort(sensor.elevation_rad, kind="stable")[dec["ring"].astype(int)]
    slot_s, key_s, laser_s = _keyed(pts, sensor, a_sim)
    # The decoder spreads each laser's firing delay over the head's rotation (clockwise).
    slot_d, key_d, _ = _keyed(dec, sensor, a_dec + omega * delay[laser_dec])
    # velodyne-decoder has no rotation rate for the VLS-128's first packet (its points come
    # uncorrected, so the correction above moves them to the slot before): leave it out.
    first = fmt.columns_per_packet(mode) if fmt.n_lasers == 128 else 0
    last = sensor.azimuth_steps - (1 if first else 0)
    ks = (slot_s >= first) & (slot_s < last)
    kd = (slot_d >= first) & (slot_d < last)
    order_s = np.argsort(key_s[ks], kind="stable")
    order_d = np.argsort(key_d[kd], kind="stable")
    s, d = pts[ks][order_s], dec[kd][order_d]
    np.testing.assert_array_equal(key_s[ks][order_s], key_d[kd][order_d])
    r_s = np.sqrt(s["x"].astype(float) ** 2 + s["y"] ** 2 + s["z"] ** 2)
    r_d = np.sqrt(d["x"].astype(float) ** 2 + d["y"] ** 2 + d["z"] ** 2)
    assert np.abs(r_s - r_d).max() <= fmt.distance_unit_m / 2 + 1e-4
    expected = a_sim[ks][order_s] - omega * delay[laser_s[ks][order_s]]
    err_deg = np.degrees(np.abs((expected - a_dec[kd][order_d] + np.pi) % (2 * np.pi) - np.pi))
    assert err_deg.max() <= 0.01
    el_s, el_d = np.arcsin(s["z"] / r_s), np.arcsin(d["z"] / r_d)
    assert np.degrees(np.abs(el_s - el_d)).max() < 1e-3
    np.testing.assert_array_equal(np.clip(np.rint(s["intensity"]), 0, 255), d["intensity"])


def test_dual_return_layout_keeps_both_echoes():
    sensor = dataclasses.replace(load_sensor("vlp32c"), return_mode="dual")
    fmt = format_for_sensor(sensor)
    steps, n_l = sensor.azimuth_steps, sensor.n_lasers
    grid = ColumnGrid(np.zeros((steps, n_l, 2), np.uint16), np.zeros((steps, n_l, 2), np.uint8), 0)
    grid.distance[100, 5] = (2500, 500)     # last at 10 m, strongest (a drop) at 2 m
    grid.reflectivity[100, 5] = (40, 90)
    grid.distance[200, 7] = (1000, 1000)    # one echo: both blocks
    grid.reflectivity[200, 7] = (30, 30)
    packets, times = encode_grid(grid, fmt, "dual", frame_start_s=T0, frame_rate_hz=10.0)
    raw = packets[100 // 6].tobytes()
    assert raw[-2] == 0x39 and raw[-1] == 0x28
    dec = np.concatenate([c for _, c in decode_packets(packets, fmt, times, calibration=sensor_calibration(sensor))])
    ranges = np.sqrt(dec["x"] ** 2 + dec["y"] ** 2 + dec["z"] ** 2)
    assert len(dec) == 3
    by_range = dict(zip(np.round(ranges, 2), dec["return_type"]))
    assert by_range[10.0] == 2 and by_range[2.0] == 1 and by_range[4.0] == 3


def test_packet_checks_and_models():
    fmt = packet_format("VLS-128")
    assert packet_format("vlp32c").model == "VLP-32C"
    with pytest.raises(ConfigError, match="unknown sensor model 'HDL-99'"):
        packet_format("HDL-99")
    assert "1000 bytes" in check_packet(b"\0" * 1000, fmt)
    vlp = bytearray(PACKET_BYTES)
    vlp[-1], vlp[-2] = 0x28, 0x37
    for k in range(12):
        vlp[100 * k:100 * k + 2] = (0xEEFF).to_bytes(2, "little")
        vlp[100 * k + 2:100 * k + 4] = ((35990 + 4 * k) % 36000).to_bytes(2, "little")  # across 0
    assert "wrong model=" in check_packet(bytes(vlp), fmt)
    assert check_packet(bytes(vlp), packet_format("VLP-32C")) is None
    bad = bytearray(vlp)
    bad[500:502] = b"\x12\x34"
    assert "block 5 id 0x3412" in check_packet(bytes(bad), packet_format("VLP-32C"))
    bad = bytearray(vlp)
    bad[702:704] = (36000).to_bytes(2, "little")
    assert "over 360" in check_packet(bytes(bad), packet_format("VLP-32C"))
    bad = bytearray(vlp)
    bad[702:704] = (1000).to_bytes(2, "little")
    assert "block 7 azimuth steps 9.86 deg" in check_packet(bytes(bad), packet_format("VLP-32C"))
    bad = bytearray(vlp)
    bad[1200:1204] = (3_600_000_000).to_bytes(4, "little")
    assert "past the hour" in check_packet(bytes(bad), packet_format("VLP-32C"))


def test_position_packet_gives_the_hour():
    t = T0 + 1234.5
    pkt = position_packet(t)
    assert len(pkt) == 512
    assert hour_start_from_position(pkt) == pytest.approx(T0 + 0.0)  # T0 is on the hour
    assert int.from_bytes(pkt[198:202], "little") == 1234_500_000
    assert hour_start_from_position(b"\0" * 512) is None


def test_simulated_stream_keeps_the_per_frame_features_of_the_bag_path():
    """simulate -> packets -> decode -> features: the same per-frame features as the simulator's own
    cloud (the bag path), intensity included: the reflectivity is the sensor's integer at the source."""
    from rainfall_core.features.frame import frame_features
    from rainfall_core.features.normalizer import MstNormalizer
    from rainfall_core.live.simsensor import SensorFrame, frame_packets
    from rainfall_core.preprocess.crop import CropBox, crop

    sensor = load_sensor("vls128")
    sim = FrameSimulator(sensor, make_scene("hall"), raw=RawCloudOptions(mode="full"))
    out = sim.frame(np.random.default_rng(8), 40.0, Stationary().pose(0.0))
    frame = SensorFrame(T0, 40.0, out.raw, (np.zeros(0), np.zeros(0)), "r", beam=out.raw_beam,
                        range_m=out.raw_range_m)
    fmt = format_for_sensor(sensor)
    # The simulator's direct path (by beam) fills the firing grid exactly as inverting the points does.
    direct = frame_to_grid(out.raw, sensor, fmt, sensor.return_mode)
    packets, times = frame_packets(frame, sensor)
    ref, _ = encode_grid(direct, fmt, sensor.return_mode, frame_start_s=T0, frame_rate_hz=sensor.frame_rate_hz)
    np.testing.assert_array_equal(packets, np.frombuffer(ref.tobytes(), np.uint8).reshape(len(ref), -1))
    assert np.all(out.raw["intensity"] == np.round(out.raw["intensity"]))
    dec = np.concatenate([c for _, c in decode_packets(packets, fmt, times, calibration=sensor_calibration(sensor))])
    assert len(dec) == len(out.raw)
    # Every reflectivity byte arrives as sent (rain echoes at 1-3, not rounded to 0).
    np.testing.assert_array_equal(np.sort(dec["intensity"]), np.sort(out.raw["intensity"]))
    box = CropBox(size_m=10.0)
    norm = MstNormalizer.for_box(box)
    f_bag = frame_features(crop(out.raw, box), box, norm)
    f_live = frame_features(crop(dec, box), box, norm)
    # Count and mean intensity within the few points the decoder's firing-delay correction moves
    # across the box's edge; range within the 4 mm distance unit; MST within 1 %.
    assert abs(f_live[0] - f_bag[0]) <= 0.002 * f_bag[0] + 2
    assert f_live[1] == pytest.approx(f_bag[1], rel=0.005)
    assert f_live[2] == pytest.approx(f_bag[2], abs=0.01)
    assert f_live[3] == pytest.approx(f_bag[3], rel=0.01)
