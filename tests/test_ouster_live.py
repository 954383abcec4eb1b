"""Ouster sources of the live mode: ``ouster://HOST?lidar_port=&metadata=`` over loopback and an
Ouster capture as ``pcap:``, behind the same interface and counters as the Velodyne ones: frames
by frame id, garbage and other sensors' packets refused and named, bad source strings one line."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
from helpers import free_udp_port
from test_ouster_packets import real_like_metadata
from test_ouster_pcap import N_FRAMES, _frames, write_capture

from rainfall_core.errors import ConfigError
from rainfall_core.io import ouster as O
from rainfall_core.io.ouster_decoder import decode_stream
from rainfall_core.io.ouster_pcap import write_metadata_file
from rainfall_core.live.sources import OusterPcapSource, OusterUdpSource, parse_source


@pytest.fixture(scope="module")
def sensor_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("ouster-live")
    meta = O.parse_metadata(real_like_metadata("RNG19_RFL8_SIG16_NIR16"), "x")
    path = write_metadata_file(root / "os1.json", meta)
    return root, O.load_metadata(path), _frames(meta, np.random.default_rng(8))


def _collect(source, n, timeout_s=20.0):
    stop = threading.Event()
    out = []
    deadline = time.monotonic() + timeout_s

    def run():
        for f in source.frames(stop):
            out.append(f)
            if len(out) >= n or time.monotonic() > deadline:
                break

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return out, stop, t


def test_ouster_udp_source_over_loopback(sensor_files):
    root, meta, frames = sensor_files
    port = free_udp_port()
    src = parse_source(f"ouster://127.0.0.1?lidar_port={port}&metadata={root / 'os1.json'}")
    assert isinstance(src, OusterUdpSource) and src.stats.kind == "ouster"
    out, stop, t = _collect(src, N_FRAMES - 1)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rng = np.random.default_rng(0)
        for packets, _times in frames:
            for k, p in enumerate(packets):
                tx.sendto(bytes(p), ("127.0.0.1", port))
                if k % 8 == 0:  # garbage of the right size, a Velodyne packet, a short one
                    tx.sendto(rng.integers(0, 256, meta.packet_bytes, dtype=np.uint8).tobytes(), ("127.0.0.1", port))
                    tx.sendto(bytes(1206), ("127.0.0.1", port))
                    tx.sendto(b"x" * 100, ("127.0.0.1", port))
                if k % 16 == 0:
                    time.sleep(0.002)  # let the receiver keep up (loopback buffers)
        tx.close()
        t.join(20)
    finally:
        stop.set()
        src.close()
    reference = decode_stream([bytes(p) for packets, _ in frames for p in packets], meta)
    assert len(out) >= N_FRAMES - 1
    for f, (t_ref, pts) in zip(out, reference):
        assert f.t_s == pytest.approx(t_ref) and np.array_equal(f.points, pts)
    st = src.stats.as_dict()
    junk = 3 * len(frames[0][0]) // 8  # per frame; the receiver stops once it has N_FRAMES - 1 frames
    assert junk * (N_FRAMES - 1) - 6 <= st["rejected_packets"] <= junk * N_FRAMES  # every junk packet refused
    assert st["frames"] == len(out) and st["lost_packets"] == 0
    assert "bytes, expected" in st["last_error"]


def test_metadata_of_another_sensor_is_the_stream_problem(sensor_files, tmp_path):
    root, meta, frames = sensor_files
    wrong = real_like_metadata("RNG19_RFL8_SIG16_NIR16")
    wrong["sensor_info"]["initialization_id"] = 99
    (tmp_path / "wrong.json").write_text(json.dumps(wrong))
    port = free_udp_port()
    src = parse_source(f"ouster://127.0.0.1?lidar_port={port}&metadata={tmp_path / 'wrong.json'}")
    out, stop, t = _collect(src, 1, timeout_s=3)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for p in frames[0][0][:20]:
            tx.sendto(bytes(p), ("127.0.0.1", port))
        tx.close()
        deadline = time.monotonic() + 5
        while src.stats.rejected_packets < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        t.join(5)
        src.close()
    assert not out and src.stats.problem.startswith("every packet is refused: initialization id 5431287")
    assert "wrong.json" in src.stats.problem


def test_ouster_capture_replayed_like_a_velodyne_one(sensor_files, tmp_path):
    root, meta, frames = sensor_files
    cap = write_capture(tmp_path / "run.pcap", meta, frames)
    src = parse_source(f"pcap:{cap}?rate=fast")
    assert isinstance(src, OusterPcapSource) and src.lossless
    out = list(src.frames(threading.Event()))
    reference = decode_stream([bytes(p) for packets, _ in frames for p in packets], meta)
    assert len(out) == N_FRAMES and all(np.array_equal(f.points, r[1]) for f, r in zip(out, reference))
    assert src.stats.ended and src.stats.rejected_packets == 0 and src.stats.frames == N_FRAMES
    # paced at the capture's rate (frames 0.1 s apart)
    t0 = time.monotonic()
    paced = list(parse_source(f"pcap:{cap}").frames(threading.Event()))
    assert len(paced) == N_FRAMES and time.monotonic() - t0 >= 0.25
    # the metadata named explicitly (no sidecar)
    bare = tmp_path / "bare.pcap"
    bare.write_bytes(cap.read_bytes())
    explicit = parse_source(f"pcap:{bare}?rate=fast&metadata={root / 'os1.json'}")
    assert len(list(explicit.frames(threading.Event()))) == N_FRAMES


def test_bad_ouster_sources_are_one_line(sensor_files, tmp_path):
    root, meta, frames = sensor_files
    cap = write_capture(tmp_path / "run.pcap", meta, frames)
    from rainfall_core.io.pcap import PcapWriter
    velo = tmp_path / "velo.pcap"
    with PcapWriter(velo) as w:
        for k in range(10):
            w.write(1.7e9 + k * 1e-3, bytes(1206))
    other = real_like_metadata("LEGACY")
    (tmp_path / "legacy.json").write_text(json.dumps(other))
    cases = [
        ("ouster://127.0.0.1?lidar_port=7502", "metadata JSON"),
        (f"ouster://127.0.0.1:7502?metadata={root / 'os1.json'}", "?lidar_port=PORT"),
        (f"ouster://127.0.0.1?lidar_port=x&metadata={root / 'os1.json'}", "lidar_port must be"),
        (f"ouster://127.0.0.1?metadata={tmp_path / 'missing.json'}", "not found"),
        (f"ouster://127.0.0.1?bad=1&metadata={root / 'os1.json'}", "unknown option(s) bad"),
        (f"pcap:{cap}?model=VLS-128", "holds OS-1-16 packets, not VLS-128"),
        (f"pcap:{velo}?metadata={root / 'os1.json'}", "Velodyne data packets"),
        (f"pcap:{cap}?metadata={tmp_path / 'legacy.json'}", "no lidar packets of 3392 bytes"),
        (f"pcap:{cap}?calibration=simulator", "calibration= is for Velodyne"),
    ]
    for spec, words in cases:
        with pytest.raises(ConfigError) as exc:
            parse_source(spec)
        assert words in str(exc.value), (spec, str(exc.value))
        assert "\n" not in str(exc.value)
    assert parse_source(f"pcap:{cap}?model=OS-1-16").fmt.model == "OS-1-16"
    assert parse_source(f"pcap:{cap}?model=os1-16").fmt.model == "OS-1-16"
