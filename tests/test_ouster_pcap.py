"""Ouster captures (pcap + metadata JSON beside it): IPv4 fragments reassembled, the index of
frames, the frames read like a bag's (the same points as the packet decoder), damage and refused
packets reported like a Velodyne capture's, and captures whose metadata is another sensor's."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_ouster_packets import SENSOR, H, W, real_like_metadata

from rainfall_core.errors import BagError, RainfallError
from rainfall_core.io import bags
from rainfall_core.io import ouster as O
from rainfall_core.io.frame import ReadLoss
from rainfall_core.io.ouster_decoder import decode_stream
from rainfall_core.io.ouster_pcap import (
    CAPTURE_MTU,
    build_index,
    capture_metadata,
    is_ouster_capture,
    iter_datagrams,
    write_metadata_file,
)
from rainfall_core.io.pcap import PcapDamageError, PcapWriter

N_FRAMES = 4


def _frames(meta, rng):
    out = []
    for f in range(N_FRAMES):
        grid = O.OusterGrid(np.zeros((W, H, meta.profile.returns), np.uint32),
                            np.zeros((W, H, meta.profile.returns), np.uint16), 0)
        c, r = rng.integers(0, W, 600), rng.integers(0, H, 600)
        grid.range_mm[c, r, 0] = rng.integers(800, 30000, 600)
        grid.reflectivity[c, r, 0] = rng.integers(1, 100, 600)
        out.append(O.encode_frame(grid, meta, frame_id=100 + f, frame_start_s=1.75e9 + 0.1 * f))
    return out


def write_capture(path, meta, frames, *, mtu=CAPTURE_MTU, imu=True, metadata=True):
    with PcapWriter(path, mtu=mtu) as w:
        for packets, times in frames:
            for p, t in zip(packets, times):
                w.write(float(t), bytes(p), port=O.LIDAR_PORT)
                if imu:
                    w.write(float(t) + 1e-4, bytes(48), port=O.IMU_PORT)  # IMU packets: other traffic
    if metadata:
        write_metadata_file(path.with_suffix(".json"), meta)
    return path


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    meta = O.parse_metadata(real_like_metadata("RNG19_RFL8_SIG16_NIR16"), "m.json")
    frames = _frames(meta, np.random.default_rng(2))
    path = write_capture(tmp_path_factory.mktemp("ouster") / "run.pcap", meta, frames)
    return path, meta, frames


def test_fragments_are_reassembled(capture):
    path, meta, frames = capture
    lidar = [d for d in iter_datagrams(path) if d.port == O.LIDAR_PORT]
    assert len(lidar) == N_FRAMES * W // 16
    assert all(len(d.payload) == meta.packet_bytes for d in lidar)
    assert lidar[0].payload == bytes(frames[0][0][0]) and lidar[-1].payload == bytes(frames[-1][0][-1])
    assert lidar[0].end - lidar[0].start > meta.packet_bytes  # several records (fragments) carried it


def test_capture_reads_like_a_bag(capture):
    path, meta, frames = capture
    assert is_ouster_capture(path)
    index = build_index(path, capture_metadata(path))
    assert len(index.t_s) == N_FRAMES and list(index.frame_id) == [100, 101, 102, 103]
    np.testing.assert_allclose(index.t_s, 1.75e9 + 0.1 * np.arange(N_FRAMES))
    assert index.counts["other_datagrams"] == N_FRAMES * W // 16 and index.counts["refused"] == 0
    info = bags.inspect_bag(path)
    assert info.storage == "pcap (OS-1-16)" and info.message_count == N_FRAMES
    reference = decode_stream([bytes(p) for packets, _ in frames for p in packets], meta)
    got = list(bags.iter_clouds(path, "/any"))
    assert [f.t_s for f in got] == pytest.approx([t for t, _ in reference])
    for f, (_t, pts) in zip(got, reference):
        np.testing.assert_array_equal(f.points, pts)
    t2 = bags.cloud_times(path, "/any")[2]
    np.testing.assert_array_equal(bags.read_cloud_at(path, "/any", int(t2)).points, reference[2][1])
    box = ((-5.0, -5.0, -1.0), (5.0, 5.0, 4.0))
    cropped = next(iter(bags.iter_clouds(path, "/any", bounds=box)))
    assert 0 < len(cropped.points) < len(reference[0][1])


def test_damage_is_reported_with_file_and_offset(capture, tmp_path):
    path, meta, frames = capture
    data = bytearray(path.read_bytes())
    bad = tmp_path / "bad.pcap"
    at = len(data) // 2
    # the next record header after the middle: a capture length of 0
    lidar = [d for d in iter_datagrams(path)]
    rec = next(d.start for d in lidar if d.start > at)
    data[rec + 8:rec + 16] = bytes(8)
    bad.write_bytes(bytes(data))
    (tmp_path / "bad.json").write_text(path.with_suffix(".json").read_text())
    with pytest.raises(PcapDamageError, match=rf"bad.pcap: record #\d+ at byte {rec} is damaged"):
        list(bags.iter_clouds(bad, "/x"))
    loss = ReadLoss()
    got = list(bags.iter_clouds(bad, "/x", loss=loss))
    assert loss.lost >= 1 and "damaged" in loss.notes[0] and len(got) >= N_FRAMES - 1


def test_metadata_of_another_sensor_or_a_velodyne_capture(capture, tmp_path):
    path, meta, frames = capture
    other = tmp_path / "other.pcap"
    other.write_bytes(path.read_bytes())
    wrong = real_like_metadata("RNG19_RFL8_SIG16_NIR16")
    wrong["sensor_info"]["prod_sn"] = "122246000293"
    (tmp_path / "other.json").write_text(json.dumps(wrong))
    with pytest.raises(BagError) as exc:
        bags.inspect_bag(other)
    assert "other.pcap" in str(exc.value) and "other.json" in str(exc.value) and "serial" in str(exc.value)
    legacy = tmp_path / "legacy.pcap"
    legacy.write_bytes(path.read_bytes())
    (tmp_path / "legacy.json").write_text(json.dumps(real_like_metadata("LEGACY")))
    with pytest.raises(BagError, match=r"no lidar packets of 3392 bytes.*legacy\.json"):
        bags.inspect_bag(legacy)
    # a Velodyne capture with an Ouster metadata file beside it
    from rainfall_core.io.velodyne import PACKET_BYTES
    velo = tmp_path / "velo.pcap"
    with PcapWriter(velo) as w:
        for k in range(20):
            w.write(1.7e9 + k * 1e-3, bytes(PACKET_BYTES))
    (tmp_path / "velo.json").write_text(json.dumps(real_like_metadata("LEGACY")))
    with pytest.raises(RainfallError, match="Velodyne data packets"):
        bags.inspect_bag(velo)


def test_unfragmented_and_legacy_captures(tmp_path):
    meta = O.simulated_metadata(SENSOR, profile="LEGACY")
    frames = _frames(meta, np.random.default_rng(4))
    path = write_capture(tmp_path / "legacy.pcap", meta, frames, mtu=None, imu=False)
    got = list(bags.iter_clouds(path, "/x"))
    reference = decode_stream([bytes(p) for packets, _ in frames for p in packets], meta)
    assert len(got) == N_FRAMES and all(np.array_equal(f.points, r[1]) for f, r in zip(got, reference))
