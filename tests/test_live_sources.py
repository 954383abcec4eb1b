"""Live sources on loopback: the simulator as a sensor, pcap replay, and bad input (malformed and
truncated packets, a wrong model=, loss and reordering, a port in use, a silent sensor)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from helpers import free_udp_port

from rainfall_core.errors import ConfigError
from rainfall_core.io.packet_decoder import PacketDecoder, decode_packets
from rainfall_core.io.pcap import PcapWriter
from rainfall_core.io.pcap_index import iter_pcap_revolutions
from rainfall_core.io.velodyne import (
    PACKET_BYTES,
    PACKET_DTYPE,
    StreamCheck,
    format_for_sensor,
    position_packet,
)
from rainfall_core.live.simsensor import frame_packets, sensor_frames, stream_udp, write_pcap_session
from rainfall_core.live.sources import parse_source
from rainfall_core.simulation import load_preset

PRESET = """
[simulation]
name = "tiny-live"
sensor = "vlp32c"
scene = "hall"
seed = 5
start_time_s = 1772582400.0
transition_s = 0.0
gap_s = 0.0
[sensor]
return_mode = "dual"
[disdrometer]
interval_s = 0.2
[output]
raw_cloud = "none"
noise_topic = true
validation_s = 1.0
[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [20.0]
segment_duration_s = 10.0
"""


@pytest.fixture(scope="module")
def preset(tmp_path_factory):
    p = tmp_path_factory.mktemp("live") / "tiny.toml"
    p.write_text(PRESET)
    return load_preset(p)


def _receive(src, n_frames, timeout_s=20.0):
    stop = threading.Event()
    got = []

    def run():
        for f in src.frames(stop):
            got.append(f)
            if len(got) >= n_frames:
                stop.set()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, stop, got


def test_simulator_stream_over_loopback(preset):
    port, pos = free_udp_port(), free_udp_port()
    src = parse_source(f"velodyne://127.0.0.1:{port}?model=VLP-32C&calibration=simulator&position_port={pos}")
    try:
        t, stop, got = _receive(src, 5)
        stats = stream_udp(sensor_frames(preset, max_frames=8), preset.sensor, "127.0.0.1", port, realtime=False,
                           position_port=pos)
        t.join(20)
        stop.set()
    finally:
        src.close()
    assert stats.frames == 8 and stats.packets == 8 * 300
    assert len(got) >= 5
    assert src.stats.rejected_packets == 0
    # The frame times are the sensor's (the session clock, via the position packets' hour), 0.1 s apart.
    times = np.array([f.t_s for f in got])
    assert abs(times[0] - preset.start_time_s) < 0.5
    assert np.allclose(np.diff(times[1:]), 0.1, atol=0.01)
    assert all(len(f.points) > 30000 for f in got[1:])


def test_port_in_use_and_wrong_options():
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    try:
        with pytest.raises(ConfigError,
                           match=r"cannot receive VLS-128 data packets on UDP 127.0.0.1:\d+ .*another program"):
            parse_source(f"velodyne://127.0.0.1:{port}?model=VLS-128&position_port=0")
    finally:
        busy.close()
    with pytest.raises(ConfigError, match="unknown sensor model 'HDL-64'"):
        parse_source("velodyne://127.0.0.1:2368?model=HDL-64")
    with pytest.raises(ConfigError, match="the host 'no-such-host.invalid' does not resolve"):
        parse_source("velodyne://no-such-host.invalid:2368?model=VLS-128")
    with pytest.raises(ConfigError, match="192.0.2.1 is not an address of this machine"):
        parse_source("velodyne://192.0.2.1:2368?model=VLS-128&position_port=0")
    with pytest.raises(ConfigError, match=r"\?model=VLS-128"):
        parse_source("velodyne://127.0.0.1:2368")
    with pytest.raises(ConfigError, match="unknown option"):
        parse_source("velodyne://127.0.0.1:2368?model=VLS-128&colour=red")
    with pytest.raises(ConfigError, match="not found"):
        parse_source("pcap:/nonexistent/file.pcap")
    with pytest.raises(ConfigError, match="none of"):
        parse_source("ftp://x")


def test_malformed_packets_wrong_model_and_silence(preset):
    port = free_udp_port()
    src = parse_source(f"velodyne://127.0.0.1:{port}?model=VLS-128&position_port=0")  # the sender is a VLP-32C
    try:
        t, stop, got = _receive(src, 1)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        frame = next(sensor_frames(preset, max_frames=1))
        packets, _ = frame_packets(frame, preset.sensor)
        raw = packets.tobytes()
        out.sendto(raw[:PACKET_BYTES], ("127.0.0.1", port))           # wrong model
        out.sendto(raw[:700], ("127.0.0.1", port))                    # truncated
        out.sendto(b"\x00" * PACKET_BYTES, ("127.0.0.1", port))       # garbage of the right size
        out.close()
        deadline = time.monotonic() + 10
        while src.stats.packets < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert src.stats.rejected_packets == 3
        assert got == []
        # Then the sensor goes silent: a status, no exception, the thread keeps waiting.
        deadline = time.monotonic() + 10
        while not src.stats.silent and time.monotonic() < deadline:
            time.sleep(0.1)
        assert src.stats.silent and "no packets" in src.stats.message
        assert t.is_alive()
        stop.set()
        t.join(5)
    finally:
        src.close()
    assert "wrong model=" in (src.stats.last_error or "") or "block id" in (src.stats.last_error or "")


def test_loss_and_reordering_are_counted():
    def pkt(k):
        b = bytearray(PACKET_BYTES)
        us = (3_599_990_000 + round(k * 53.33)) % 3_600_000_000  # crosses the top of the hour
        b[1200:1204] = us.to_bytes(4, "little")
        return bytes(b)

    lc = StreamCheck()
    order = list(range(0, 40)) + [45, 46, 44] + list(range(47, 300)) + list(range(1300, 1310))
    for k in order:  # 40-43 lost, 44 late; 300-1299 lost (a long stall)
        lc.check(pkt(k))
    assert lc.reordered == 1
    assert lc.lost == 4 + 1000
    # A pause of the stream (the sensor stopped for 2 s and came back) is a gap, not 37,500 lost packets.
    for k in range(40_000, 40_040):
        lc.check(pkt(k))
    assert lc.lost == 4 + 1000 and lc.gaps == 0 and lc.resyncs == 1


def _garbage(rng, fmt, like: bytes, n: int) -> list[bytes]:
    """Random-bodied packets with every header byte right: block ids of the model, return mode,
    product id; azimuths and timestamps random (half of them with in-packet steps that pass)."""
    out = []
    banks = np.frombuffer(like[:1200], dtype=PACKET_DTYPE["blocks"].base)["bank"]
    for k in range(n):
        b = bytearray(rng.integers(0, 256, PACKET_BYTES, dtype=np.uint8).tobytes())
        blocks = np.frombuffer(b, dtype=PACKET_DTYPE["blocks"].base, count=12)
        blocks["bank"] = banks
        if k % 2:  # a plausible azimuth sequence inside the packet: only the stream check can tell
            blocks["azimuth"] = (rng.integers(0, 36000) + 40 * np.arange(12) // 2) % 36000
        b[-2:] = like[-2:]
        out.append(bytes(b))
    return out


def test_garbage_packets_with_valid_headers_are_refused(preset):
    """6,000 random-bodied packets with valid headers interleaved with a real stream: every one is
    refused, the revolutions are those of the clean stream, and loss stays bounded by the
    packets seen (the issue saw 1,574 'revolutions' and 1.6e10 lost packets)."""
    fmt = format_for_sensor(preset.sensor)
    frames = list(sensor_frames(preset, max_frames=12))
    good = [p.tobytes() for f in frames for p in frame_packets(f, preset.sensor)[0]]
    clean = decode_packets(good, fmt, calibration=None)
    rng = np.random.default_rng(1)
    garbage = _garbage(rng, fmt, good[0], 6000)
    mixed: list[bytes] = []
    for k, p in enumerate(good):
        mixed.append(p)
        mixed.extend(garbage[k * 6000 // len(good):(k + 1) * 6000 // len(good)])
    dec = PacketDecoder(fmt)
    revs = [r for p in mixed if (r := dec.feed(0.0, p)) is not None]
    last = dec.finish()
    revs += [last] if last is not None else []
    assert dec.rejected == 6000, dec.last_error
    assert len(revs) == len(clean)
    for (_, a), (_, b) in zip(revs, clean):
        assert len(a) == len(b)
    assert dec.stream.lost <= dec.accepted and dec.stream.lost == 0
    assert dec.stream.reordered == 0


def test_pcap_session_replay_and_damage(preset, tmp_path):
    session = write_pcap_session(preset, tmp_path / "s", progress=False)
    pcap = session.recordings[0].bag
    revs = list(iter_pcap_revolutions(pcap))
    assert 98 <= len(revs) <= 101
    assert abs(revs[0][0] - preset.start_time_s) < 0.2
    src = parse_source(f"pcap:{pcap}?rate=fast")
    stop = threading.Event()
    frames = list(src.frames(stop))
    assert len(frames) == len(revs) and src.stats.ended and src.stats.position_packets >= 9
    # A pcap cut in the middle of a record (a killed tcpdump) ends cleanly.
    cut = tmp_path / "cut.pcap"
    data = pcap.read_bytes()
    cut.write_bytes(data[: len(data) // 2 + 333])
    part = list(parse_source(f"pcap:{cut}?rate=fast").frames(stop))
    assert 40 <= len(part) <= 55
    bogus = tmp_path / "bogus.pcap"
    bogus.write_bytes(b"not a pcap file at all" * 10)
    with pytest.raises(ConfigError, match="not a pcap file"):
        parse_source(f"pcap:{bogus}")


def test_pcap_writer_is_atomic(tmp_path):
    path = tmp_path / "x.pcap"
    with pytest.raises(RuntimeError):
        with PcapWriter(path) as w:
            w.write(1.0, position_packet(1.0), 8308)
            raise RuntimeError("boom")
    assert not path.exists() and list(tmp_path.iterdir()) == []


def test_bag_source_replays_a_session(sim_session_dir):
    from rainfall_core.io.bags import topic_message_count
    from rainfall_core.io.session import load_session
    session = load_session(sim_session_dir)
    src = parse_source(f"bag:{sim_session_dir}?rate=fast&topic={session.topics.noise}")
    frames = list(src.frames(threading.Event()))
    assert len(frames) == topic_message_count(session.recordings[0].bag, session.topics.noise)
    assert src.stats.ended and np.all(np.diff([f.t_s for f in frames]) > 0)
    with pytest.raises(ConfigError, match="no recording named 'nope'"):
        parse_source(f"bag:{sim_session_dir}?recording=nope")
