"""A bag that cannot be read to its end stops the read (bag, topic, position), or, with
``--allow-partial``, is read past the damage with the loss counted and recorded. Each damage is
tried on a bag with the CRCs BagWriter writes and on one without (as rosbags writes them)."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2.storage_mcap import McapReader
from synthetic_session import Spec, strip_mcap_crcs, write_session

from app.cli import main
from rainfall_core.errors import BagError
from rainfall_core.io.bags import ReadLoss, cloud_times, iter_clouds
from rainfall_core.io.bagwriter import BagWriter
from rainfall_core.problem import load_problem

T0_NS = 1_767_225_600_000_000_000
N_MESSAGES = 24
DT_NS = 100_000_000


def _multi_chunk_bag(path: Path) -> Path:
    """An MCAP bag of 24 clouds of 20,000 points (320 kB each: ~4 messages per 1 MiB chunk)."""
    rng = np.random.default_rng(3)
    with BagWriter(path, "mcap") as bag:
        for i in range(N_MESSAGES):
            pts = rng.uniform(-5, 5, (20_000, 4)).astype(np.float32)
            bag.write_cloud("/points", pts, T0_NS + i * DT_NS)
    return path


def _chunks(bag: Path) -> list:
    mcap = next(bag.glob("*.mcap"))
    reader = McapReader(mcap)
    reader.open()
    try:
        return list(reader.chunks)
    finally:
        reader.close()


def _middle_chunk_messages(bag: Path) -> tuple[int, int, int]:
    """(data offset of the middle chunk's first record, its first message index, its message count)."""
    chunks = _chunks(bag)
    assert len(chunks) >= 3
    k = len(chunks) // 2
    before = sum(sum(c.channel_count.values()) for c in chunks[:k])
    c = chunks[k]
    return c.chunk_start_offset + 9 + 40 + len(c.compression), before, sum(c.channel_count.values())


@pytest.fixture(scope="module", params=["crc", "no-crc"])
def clean_bag(tmp_path_factory, request) -> Path:
    bag = _multi_chunk_bag(tmp_path_factory.mktemp("bags") / "clean")
    return bag if request.param == "crc" else strip_mcap_crcs(bag)


def _damaged(clean: Path, tmp_path: Path, how: str) -> tuple[Path, int, int]:
    bag = tmp_path / "bag"
    shutil.copytree(clean, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    offset, first, count = _middle_chunk_messages(bag)
    if how == "record-header":
        # An unknown opcode with a huge length: the reader skips to the end of the chunk without
        # an error (the case that used to lose the chunk's messages silently).
        data[offset] = 0x7F
        data[offset + 1:offset + 9] = struct.pack("<Q", 2**40)
    elif how == "flipped-bytes":
        # 64 bytes in the middle of the chunk's first record header and data, flipped.
        for k in range(64):
            data[offset + k] ^= 0xFF
    mcap.write_bytes(bytes(data))
    return bag, first, count


def test_clean_bag_reads_every_message(clean_bag):
    loss = ReadLoss()
    frames = list(iter_clouds(clean_bag, "/points", loss=loss))
    assert len(frames) == N_MESSAGES and loss.lost == 0 and loss.notes == []


@pytest.mark.parametrize("how", ["record-header", "flipped-bytes"])
def test_damaged_chunk_stops_the_read_naming_bag_topic_and_position(clean_bag, tmp_path, how):
    bag, first, _ = _damaged(clean_bag, tmp_path, how)
    with pytest.raises(BagError) as err:
        list(iter_clouds(bag, "/points"))
    text = str(err.value)
    assert str(bag) in text and "topic /points" in text
    # the position: the first message of the damaged chunk (its number or its bag time)
    t_first = (T0_NS + first * DT_NS) / 1e9
    assert f"#{first}" in text or f"{t_first:.3f}" in text


@pytest.mark.parametrize("how", ["record-header", "flipped-bytes"])
def test_allow_partial_reads_past_the_damage_and_counts_the_loss(clean_bag, tmp_path, how):
    bag, first, count = _damaged(clean_bag, tmp_path, how)
    loss = ReadLoss()
    frames = list(iter_clouds(bag, "/points", loss=loss))
    times = [f.bag_time_ns for f in frames]
    lost_times = {T0_NS + (first + k) * DT_NS for k in range(count)}
    # exactly the damaged chunk's messages are missing; everything after it is read again
    assert loss.lost == count and len(frames) == N_MESSAGES - count
    assert set(times) == {T0_NS + i * DT_NS for i in range(N_MESSAGES)} - lost_times
    assert len(loss.notes) == 1 and str(bag) in loss.notes[0] and "topic /points" in loss.notes[0]
    # a time-chunked read (as a worker does) sees the same loss in its range only
    mid = (T0_NS + (first + count // 2) * DT_NS) / 1e9
    a, b = ReadLoss(), ReadLoss()
    n = len(list(iter_clouds(bag, "/points", stop_s=mid, loss=a))) + len(list(iter_clouds(bag, "/points",
                                                                                           start_s=mid, loss=b)))
    assert n == N_MESSAGES - count and a.lost + b.lost == count


def test_cloud_times_of_a_damaged_bag_is_an_error(clean_bag, tmp_path):
    assert len(cloud_times(clean_bag, "/points")) == N_MESSAGES
    bag, first, count = _damaged(clean_bag, tmp_path, "record-header")
    t_first = (T0_NS + first * DT_NS) / 1e9
    k = len(_chunks(bag)) // 2
    with pytest.raises(BagError, match=rf"topic /points: (chunk {k + 1} of .* fails its CRC-32 check: messages "
                                       rf"#{first}\.\.#{first + count - 1} \(bag time {t_first:.3f}\.\."
                                       rf"|{count} of {N_MESSAGES} messages .* \(first at bag time {t_first:.3f} s)"):
        cloud_times(bag, "/points")


# ----------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def damaged_session(tmp_path_factory):
    session = write_session(tmp_path_factory.mktemp("corrupt") / "s", Spec(rates_mmh=(10.0, 30.0)))
    bag = session.recordings[0].bag
    mcap = next(bag.glob("*.mcap"))
    reader = McapReader(mcap)
    reader.open()
    chunks, channels = list(reader.chunks), dict(reader.channels)
    reader.close()
    noise_id = next(cid for cid, ch in channels.items() if ch.topic == "/lidar/rain_noise")
    k = next(i for i, c in enumerate(chunks) if i >= len(chunks) // 2 and c.channel_count.get(noise_id))
    c = chunks[k]
    data = bytearray(mcap.read_bytes())
    offset = c.chunk_start_offset + 9 + 40 + len(c.compression)
    data[offset] = 0x7F
    data[offset + 1:offset + 9] = struct.pack("<Q", 2**40)
    mcap.write_bytes(bytes(data))
    return session, c.channel_count[noise_id]


def test_features_on_a_damaged_bag_exits_2_and_writes_nothing(damaged_session, tmp_path, capsys):
    session, _ = damaged_session
    out = tmp_path / "p.npz"
    assert main(["features", str(session.root), "--out", str(out), "--quiet", "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert str(session.recordings[0].bag) in err and "topic /lidar/rain_noise" in err and "bag time" in err
    assert "--allow-partial" in err and "Traceback" not in err
    assert not out.exists()


def test_features_allow_partial_reports_the_loss_in_output_and_metadata(damaged_session, tmp_path, capsys):
    session, lost = damaged_session
    out = tmp_path / "p.npz"
    assert main(["features", str(session.root), "--out", str(out), "--quiet", "--allow-partial"]) == 0
    err = capsys.readouterr().err
    assert f"{lost} of 400 messages" in err and "could not be read" in err
    partial = load_problem(out).metadata["partial"]
    rec = partial["recordings"]["run"]
    assert partial["lost_messages"] == lost and rec["lost_messages"] == lost and rec["read_messages"] == 400 - lost
    assert rec["topic"] == "/lidar/rain_noise" and rec["notes"] and json.dumps(partial)
    # the partial table was not cached: a strict run still stops
    assert main(["features", str(session.root), "--out", str(tmp_path / "q.npz"), "--quiet"]) == 2
    assert "cannot be read" in capsys.readouterr().err
    # a CSV output has nowhere to record the loss: refused up front
    assert main(["features", str(session.root), "--out", str(tmp_path / "p.csv"), "--quiet",
                 "--allow-partial"]) == 2
    assert "needs an .npz" in capsys.readouterr().err


def test_background_noise_allow_partial_counts_the_occupancy_pass_loss(damaged_session, tmp_path, capsys):
    session, _ = damaged_session
    bag = session.recordings[0].bag
    expected = ReadLoss()
    n_read = len(list(iter_clouds(bag, "/lidar/points", loss=expected)))
    assert expected.lost > 0  # the damaged chunk holds messages of the cloud topic too
    base = ["features", str(session.root), "--quiet", "--noise", "background"]
    # strict: the occupancy pass (the first read of the cloud topic) stops with a message
    assert main([*base, "--out", str(tmp_path / "s.npz"), "--no-cache"]) == 2
    err = capsys.readouterr().err
    assert str(bag) in err and "topic /lidar/points" in err and "Traceback" not in err
    assert not (tmp_path / "s.npz").exists()
    # tolerant, in 2 workers sharing one cached occupancy pass: the loss is counted once
    out = tmp_path / "p.npz"
    assert main([*base, "--out", str(out), "--allow-partial", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert f"background occupancy pass could not read {expected.lost} messages" in err
    partial = load_problem(out).metadata["partial"]
    rec = partial["recordings"]["run"]
    assert partial["background_lost_messages"] == rec["background_lost_messages"] == expected.lost
    assert rec["lost_messages"] == expected.lost and rec["read_messages"] == n_read
    assert rec["topic"] == "/lidar/points"
    bg_notes = [n for n in rec["notes"] if n.startswith("background occupancy pass: ")]
    assert len(bg_notes) == len(expected.notes) and str(bag) in bg_notes[0]
    # the cached partial occupancy model does not serve a strict run: it still stops
    assert main([*base, "--out", str(tmp_path / "q.npz")]) == 2
    assert "topic /lidar/points" in capsys.readouterr().err
    # and a tolerant serial run reuses it and reports the same loss
    assert main([*base, "--out", str(tmp_path / "r.npz"), "--allow-partial", "--workers", "1"]) == 0
    capsys.readouterr()
    serial = load_problem(tmp_path / "r.npz").metadata["partial"]["recordings"]["run"]
    assert {k: serial[k] for k in ("background_lost_messages", "lost_messages", "read_messages")} == \
        {k: rec[k] for k in ("background_lost_messages", "lost_messages", "read_messages")}
    assert [n for n in serial["notes"] if n.startswith("background occupancy pass: ")] == bg_notes
