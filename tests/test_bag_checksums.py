"""CRC-32s of MCAP bags (issue 22): BagWriter stores each chunk's, the data section's and the
summary's; a damaged byte inside a point cloud then stops `rainfall features` naming the bag,
topic, chunk and messages (``--allow-partial`` reads on and records the loss) instead of giving
silently wrong features. Bags without CRCs (rosbags, other writers) still read."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from cliutil import one_line_error
from rosbags.rosbag2.storage_mcap import McapReader
from synthetic_session import Spec, flip_point_data, strip_mcap_crcs, write_session

from app.cli import main
from rainfall_core.errors import BagError
from rainfall_core.io.bags import iter_clouds, verify_bag
from rainfall_core.io.bagwriter import BagWriter
from rainfall_core.problem import load_problem

NOISE = "/lidar/rain_noise"
T0_NS = 1_767_225_600_000_000_000


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _chunks_and_channels(bag: Path) -> tuple[list, dict]:
    reader = McapReader(_mcap(bag))
    reader.open()
    try:
        return list(reader.chunks), {cid: ch.topic for cid, ch in reader.channels.items()}
    finally:
        reader.close()


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("crc") / "s", Spec(rates_mmh=(10.0, 40.0))).root


@pytest.fixture
def damaged(session_dir, tmp_path) -> tuple[Path, list[int]]:
    """A copy of the session with 1 KiB of point data flipped (XOR 0x40) in three rain-noise messages."""
    root = tmp_path / "s"
    shutil.copytree(session_dir, root)
    return root, flip_point_data(root / "run", NOISE)


def test_bagwriter_stores_the_chunk_data_section_and_summary_crcs(tmp_path) -> None:
    rng = np.random.default_rng(0)
    with BagWriter(tmp_path / "bag") as bag:
        for i in range(12):  # ~4 clouds per 1 MiB chunk: several chunks
            bag.write_cloud("/points", rng.uniform(-5, 5, (20_000, 4)).astype(np.float32), T0_NS + i * 10**8)
            bag.write_float("/rate", T0_NS + i * 10**8, 1.0)
    data = _mcap(tmp_path / "bag").read_bytes()
    chunks, _ = _chunks_and_channels(tmp_path / "bag")
    assert len(chunks) >= 3
    for c in chunks:  # the CRC of each chunk's uncompressed records, where the MCAP format keeps it
        records = c.chunk_start_offset + 9 + 28 + 4 + len(c.compression) + 8
        assert c.compression == ""
        stored = struct.unpack_from("<I", data, c.chunk_start_offset + 9 + 24)[0]
        assert stored == zlib.crc32(data[records:records + c.uncompressed_size]) != 0
    footer = len(data) - 8 - 29
    summary_start, _, summary_crc = struct.unpack_from("<QQI", data, footer + 9)
    data_end = summary_start - 13  # the Data End record ends the data section
    assert data[data_end] == 0x0F
    assert struct.unpack_from("<I", data, data_end + 9)[0] == zlib.crc32(data[:data_end])
    assert summary_crc == zlib.crc32(data[summary_start:footer + 25])
    assert verify_bag(tmp_path / "bag") == "CRC-32 verified: {0} of {0} chunks, data section, summary".format(
        len(chunks))


def test_flipped_point_data_stops_features_naming_bag_topic_chunk_and_messages(damaged, tmp_path, capsys) -> None:
    root, _ = damaged
    out = tmp_path / "p.npz"
    line = one_line_error(capsys, ["features", str(root), "--out", str(out), "--quiet", "--no-cache"])
    assert str(root / "run") in line and f"topic {NOISE} messages #" in line
    assert "chunk " in line and "fails its CRC-32 check" in line and "bag time" in line
    assert "--allow-partial" in line
    assert not out.exists()


def test_allow_partial_reads_on_and_records_the_damaged_chunks(damaged, session_dir, tmp_path, capsys) -> None:
    root, times = damaged
    chunks, channels = _chunks_and_channels(root / "run")
    noise_id = next(cid for cid, t in channels.items() if t == NOISE)
    hit = {k for k, c in enumerate(chunks) for t in times if c.message_start_time <= t <= c.message_end_time}
    expected = sum(chunks[k].channel_count[noise_id] for k in hit)
    out = tmp_path / "p.npz"
    assert main(["features", str(root), "--out", str(out), "--quiet", "--no-cache", "--allow-partial"]) == 0
    capsys.readouterr()
    partial = load_problem(out).metadata["partial"]
    assert partial["lost_messages"] == expected  # the damaged chunks' rain-noise messages, no more
    notes = partial["recordings"]["run"]["notes"]
    assert len(notes) == len(hit) and all("fails its CRC-32 check" in n and "chunk " in n for n in notes)


def test_a_bag_without_crcs_still_reads_to_the_same_features(session_dir, tmp_path, capsys) -> None:
    plain = tmp_path / "plain"
    shutil.copytree(session_dir, plain)
    strip_mcap_crcs(plain / "run")
    assert verify_bag(plain / "run") == "none stored (written without CRCs)"
    for name, root in (("crc", session_dir), ("plain", plain)):
        assert main(["features", str(root), "--out", str(tmp_path / f"{name}.npz"), "--quiet", "--no-cache"]) == 0
    capsys.readouterr()
    a, b = load_problem(tmp_path / "crc.npz"), load_problem(tmp_path / "plain.npz")
    assert np.array_equal(a.X_train, b.X_train) and np.array_equal(a.X_val, b.X_val)


def test_the_reader_names_the_chunk_and_its_messages(damaged) -> None:
    root, times = damaged
    chunks, _ = _chunks_and_channels(root / "run")
    k = next(k for k, c in enumerate(chunks) if c.message_start_time <= times[0] <= c.message_end_time)
    with pytest.raises(BagError, match=rf"topic {NOISE}: chunk {k + 1} of {len(chunks)} \(byte "
                                       rf"{chunks[k].chunk_start_offset}\) fails its CRC-32 check: \d+ messages, "
                                       r"#\d+\.\.#\d+ \(bag time"):
        list(iter_clouds(root / "run", NOISE))


def test_inspect_lists_the_checksums_and_stops_at_a_damaged_chunk(session_dir, damaged, capsys) -> None:
    assert main(["inspect", str(session_dir / "run")]) == 0
    assert "checksums CRC-32 verified: " in capsys.readouterr().out
    root, _ = damaged
    line = one_line_error(capsys, ["inspect", str(root / "run")])
    assert "fails its CRC-32 check" in line and f"topic {NOISE} messages #" in line


def test_damage_between_the_chunks_fails_the_data_section_crc(session_dir, tmp_path) -> None:
    root = tmp_path / "s"
    shutil.copytree(session_dir, root)
    chunks, _ = _chunks_and_channels(root / "run")
    mcap = _mcap(root / "run")
    data = bytearray(mcap.read_bytes())
    data[min(chunks[1].message_index_offsets.values()) + 20] ^= 0x01  # a log time in a message index
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r"data section fails its CRC-32 check \(stored [0-9a-f]+\) while every "
                                       "chunk passes its own"):
        verify_bag(root / "run")


def test_a_damaged_summary_is_refused_when_the_bag_is_opened(session_dir, tmp_path) -> None:
    root = tmp_path / "s"
    shutil.copytree(session_dir, root)
    mcap = _mcap(root / "run")
    data = bytearray(mcap.read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)[0]
    data[summary_start + 40] ^= 0x01
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match="summary .* fails its CRC-32 check"):
        list(iter_clouds(root / "run", NOISE))


def test_crcs_stay_right_when_the_file_object_is_replaced_mid_write(tmp_path) -> None:
    """A durable writer's salvage truncates the file and writes on through a new file object:
    the chunks written after that get their CRCs in place, the data section's from the file."""
    rng = np.random.default_rng(1)
    writer = BagWriter(tmp_path / "bag").open()
    for i in range(6):
        writer.write_cloud("/points", rng.uniform(-5, 5, (20_000, 4)).astype(np.float32), T0_NS + i * 10**8)
    storage = writer._writer.storage
    storage.bio.flush()
    raw = open(storage.path, "r+b")  # noqa: SIM115 - handed over to the storage, which closes it
    raw.seek(storage.bio.tell())
    storage.bio = raw
    for i in range(6, 12):
        writer.write_cloud("/points", rng.uniform(-5, 5, (20_000, 4)).astype(np.float32), T0_NS + i * 10**8)
    writer.close()
    chunks, _ = _chunks_and_channels(tmp_path / "bag")
    assert verify_bag(tmp_path / "bag") == f"CRC-32 verified: {len(chunks)} of {len(chunks)} chunks, data section, " \
                                           "summary"
    assert len(list(iter_clouds(tmp_path / "bag", "/points"))) == 12
