"""CRC-32 checksums of MCAP bags: written by :class:`rainfall_core.io.bagwriter.BagWriter`, checked
when a bag is read.

The MCAP format keeps three CRC-32s (zlib's polynomial), each 0 when "not available":

* each **chunk**'s, of its uncompressed records (the messages). rosbags' reader checks it on every
  chunk it reads, so a damaged message of a bag that has it stops the read (``io.bags`` names the
  bag, topic, chunk and message range);
* the **data section**'s, of every byte from the start of the file up to the Data End record
  (chunks, message indexes, record headers): :func:`verify_mcap` checks it in one pass;
* the **summary**'s, of the summary, the summary offsets and the footer up to the CRC (the index
  a reader finds the chunks by): :func:`check_summary_crc` checks it when a bag is opened.

rosbags writes all three as 0, so a flipped byte inside a point cloud went unnoticed and gave
wrong features. :class:`ChecksummedMcapWriter` is rosbags' MCAP storage writer with the three
CRCs filled in, computed as the bytes go to disk (no second pass over the file). Bags without
CRCs (other writers) read as before.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from rosbags.rosbag2.storage_mcap import McapWriter

from rainfall_core.errors import BagError

MAGIC = b"\x89MCAP0\r\n"
#: Opcode and record sizes of the MCAP records the checks look at.
OP_DATA_END = 0x0F
DATA_END_BYTES = 1 + 8 + 4  # opcode, record length, data_section_crc
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, summary_offset_start, summary_crc
#: Where a chunk record keeps its CRC: after opcode and length, message start/end time and uncompressed size.
CHUNK_CRC_AT = 1 + 8 + 8 + 8 + 8


def _le32(value: int) -> bytes:
    return struct.pack("<I", value & 0xFFFFFFFF)


class _CrcFile:
    """A binary file being written, with the running CRC-32 of every byte written through it.

    ``patch(offset, data)`` replaces bytes not yet written (a chunk's CRC field, known before the
    chunk record is written): they reach the disk and the CRC already corrected. ``mark()`` starts
    remembering the CRC at the start of each write from then on (:meth:`crc_at`), so that the CRC
    of the data section can be read off once the writer has written past its end.
    """

    def __init__(self, raw: BinaryIO, crc: int, position: int) -> None:
        self.raw = raw
        self.crc = crc
        self.position = position
        self._patches: list[tuple[int, bytes]] = []
        self._marks: dict[int, int] | None = None
        #: Set once someone seeks in the file: the running CRC no longer covers ``[0, position)``.
        self.moved = False

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        end = self.position + len(view)
        pending = [(at, b) for at, b in self._patches if at < end and at + len(b) > self.position]
        if pending:
            buf = bytearray(view)
            for at, b in pending:
                lo, hi = max(at, self.position), min(at + len(b), end)
                buf[lo - self.position:hi - self.position] = b[lo - at:hi - at]
            self._patches = [(at, b) for at, b in self._patches if at + len(b) > end]
            view = memoryview(buf)
        if self._marks is not None:
            self._marks[self.position] = self.crc
        written = self.raw.write(view)
        self.crc = zlib.crc32(view, self.crc)
        self.position = end
        return written if written is not None else len(view)

    def tell(self) -> int:
        return self.position

    def seek(self, offset: int, whence: int = 0) -> int:
        """Move in the file (a wrapper around this file writes a chunk CRC in place): positions
        stay right, the data section's CRC is then read off the file (:meth:`crc_at` says None)."""
        self.position = self.raw.seek(offset, whence)
        self.moved = True
        return self.position

    def patch(self, offset: int, data: bytes) -> None:
        self._patches.append((offset, bytes(data)))

    def mark(self) -> None:
        self._marks = {}

    def crc_at(self, offset: int) -> int | None:
        """The CRC of bytes ``[0, offset)``, if a write started at ``offset`` after :meth:`mark`."""
        return None if self._marks is None or self.moved else self._marks.get(offset)

    def __getattr__(self, name: str) -> Any:  # flush, close, fileno, seek, ...: the file's own
        return getattr(self.raw, name)


class ChecksummedMcapWriter(McapWriter):
    """rosbags' MCAP storage writer that fills in the chunk, data-section and summary CRCs.

    Installed by :class:`rainfall_core.io.bagwriter.BagWriter` through a rosbags ``Writer`` whose
    MCAP plugin is this class. When the file object is replaced under it (the durable writer's
    salvage truncates the file and reopens it), later chunk CRCs are written in place and the
    data-section CRC is computed from the file at the end.
    """

    def __init__(self, path: Path, compression: Any) -> None:
        super().__init__(path, compression)
        self.bio.flush()
        head = self.path.read_bytes()  # magic and header record, written by rosbags
        self._crc_file = _CrcFile(self.bio, zlib.crc32(head), len(head))
        self.bio = self._crc_file  # type: ignore[assignment]  # quacks like the BufferedWriter

    def close_chunk(self) -> None:
        with self.chunk.bio.getbuffer() as records:
            crc = zlib.crc32(records)
        start = self.bio.tell()
        if self.bio is self._crc_file:
            self._crc_file.patch(start + CHUNK_CRC_AT, _le32(crc))
            super().close_chunk()
            return
        super().close_chunk()
        end = self.bio.tell()
        self.bio.seek(start + CHUNK_CRC_AT)
        self.bio.write(_le32(crc))
        self.bio.seek(end)

    def close(self, version: int, metadata: str) -> None:
        if self.chunk.bio.tell():
            self.close_chunk()
        tracked = self.bio is self._crc_file
        if tracked:
            self._crc_file.mark()
        super().close(version, metadata)  # metadata, Data End (CRC 0), summary, footer (CRC 0); closes the file
        with self.path.open("r+b") as f:
            size = f.seek(0, 2)
            layout = _layout(f, size, self.path)
            if layout.data_end is None:
                return
            crc = self._crc_file.crc_at(layout.data_end) if tracked else None
            if crc is None:
                crc = _file_crc(f, 0, layout.data_end)
            f.seek(layout.data_end + 9)
            f.write(_le32(crc))
            summary_crc = _file_crc(f, layout.summary_start, layout.footer_start + FOOTER_BYTES - 4) \
                if layout.summary_start else 0
            f.seek(layout.footer_start + FOOTER_BYTES - 4)
            f.write(_le32(summary_crc))


@dataclass(frozen=True)
class _Layout:
    footer_start: int
    summary_start: int  # 0: no summary
    data_end: int | None  # offset of the Data End record, None if not found
    data_crc: int
    summary_crc: int


def _layout(f: BinaryIO, size: int, path: Path) -> _Layout:
    """Where the footer, the summary and the Data End record of the open MCAP file ``f`` are."""
    if size < len(MAGIC) * 2 + FOOTER_BYTES:
        raise BagError(f"{path}: not an MCAP file (too short)")
    footer_start = size - len(MAGIC) - FOOTER_BYTES
    f.seek(footer_start)
    footer = f.read(FOOTER_BYTES)
    if footer[0] != 0x02 or struct.unpack_from("<Q", footer, 1)[0] != FOOTER_BYTES - 9:
        raise BagError(f"{path}: the MCAP footer is damaged")
    summary_start, _, summary_crc = struct.unpack_from("<QQI", footer, 9)
    end = summary_start or footer_start
    data_end, data_crc = None, 0
    if len(MAGIC) <= end - DATA_END_BYTES and end <= footer_start:
        f.seek(end - DATA_END_BYTES)
        rec = f.read(DATA_END_BYTES)
        if rec[0] == OP_DATA_END and struct.unpack_from("<Q", rec, 1)[0] == 4:
            data_end, data_crc = end - DATA_END_BYTES, struct.unpack_from("<I", rec, 9)[0]
    return _Layout(footer_start, summary_start, data_end, data_crc, summary_crc)


def _file_crc(f: BinaryIO, start: int, stop: int, block: int = 8 << 20) -> int:
    crc = 0
    f.seek(start)
    left = stop - start
    while left > 0:
        data = f.read(min(block, left))
        if not data:
            break
        crc = zlib.crc32(data, crc)
        left -= len(data)
    return crc


def check_summary_crc(path: str | Path, f: BinaryIO | None = None) -> bool:
    """Check the summary CRC of the MCAP file ``path`` (``f``: the file, open for reading).

    Returns whether the file has one; raises :class:`BagError` when it does not match (the index a
    reader finds the chunks by is damaged)."""
    p = Path(path)
    if f is None:
        with p.open("rb") as g:
            return check_summary_crc(p, g)
    size = f.seek(0, 2)
    layout = _layout(f, size, p)
    if not layout.summary_crc or not layout.summary_start:
        return False
    crc = _file_crc(f, layout.summary_start, layout.footer_start + FOOTER_BYTES - 4)
    if crc != layout.summary_crc:
        raise BagError(f"{p}: the MCAP summary (the index of its chunks) fails its CRC-32 check "
                       f"(stored {layout.summary_crc:08x}, computed {crc:08x}): the bag is damaged there")
    return True


@dataclass(frozen=True)
class McapChecksums:
    """What :func:`verify_mcap` found: chunks in the index and how many carry a CRC, and whether the
    data section and the summary have one (each checked when present)."""

    chunks: int
    chunk_crcs: int
    data_crc: bool
    summary_crc: bool

    def describe(self) -> str:
        if not (self.chunk_crcs or self.data_crc or self.summary_crc):
            return "none stored (written without CRCs)"
        parts = [f"{self.chunk_crcs} of {self.chunks} chunks"] + (["data section"] if self.data_crc else []) + \
            (["summary"] if self.summary_crc else [])
        return "CRC-32 verified: " + ", ".join(parts)


def verify_mcap(path: str | Path, *, topics: Collection[str] | None = None) -> McapChecksums:
    """Check every CRC the MCAP file ``path`` carries: summary, data section and (when the data
    section has none, or fails) each chunk's. One pass over the file when all is well.

    Raises :class:`BagError` naming the bag and the damaged chunk (number, byte offset, the
    messages it holds of each of ``topics`` (default: all) and their bag times) or the damaged
    part of the file.
    """
    from rosbags.rosbag2.storage_mcap import McapReader, ReaderError, decompress

    p = Path(path)
    reader = McapReader(p)
    try:
        reader.open()
    except ReaderError as exc:
        raise BagError(f"{p}: cannot read bag: {exc}") from None
    try:
        chunks = list(reader.chunks)
        names = {cid: ch.topic for cid, ch in reader.channels.items()}
    finally:
        reader.close()
    with p.open("rb") as f:
        size = f.seek(0, 2)
        summary = check_summary_crc(p, f)
        layout = _layout(f, size, p)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            data_ok = None
            if layout.data_end is not None and layout.data_crc:
                data_ok = zlib.crc32(memoryview(mm)[:layout.data_end]) == layout.data_crc
            stored = [struct.unpack_from("<I", mm, c.chunk_start_offset + CHUNK_CRC_AT)[0] for c in chunks]
            if not data_ok:  # no data-section CRC, or it fails: which chunk?
                for k, c in enumerate(chunks):
                    if not stored[k]:
                        continue
                    start = c.chunk_start_offset + CHUNK_CRC_AT + 4 + 4 + len(c.compression) + 8
                    try:
                        decompress(mm[start:start + c.compressed_size], c.compression, c.uncompressed_size,
                                   stored[k])
                    except Exception as exc:  # noqa: BLE001 - a checksum or size mismatch, a bad compressed stream
                        why = "fails its CRC-32 check" if "checksum" in str(exc).lower() else f"is corrupt ({exc})"
                        raise BagError(f"{p}: chunk {k + 1} of {len(chunks)} (byte {c.chunk_start_offset}) {why}: "
                                       f"{_contents(chunks, k, names, topics)} cannot be read; "
                                       "the bag is damaged there (rainfall features --allow-partial reads on past "
                                       "it)") from None
    if data_ok is False:
        raise BagError(f"{p}: the MCAP data section fails its CRC-32 check (stored {layout.data_crc:08x}) while "
                       "every chunk passes its own: the damage lies in the message indexes or record headers "
                       "between the chunks")
    return McapChecksums(len(chunks), sum(1 for c in stored if c), bool(data_ok), summary)


def _contents(chunks: list[Any], k: int, names: dict[int, str], topics: Collection[str] | None) -> str:
    """``topic /a messages #40..#51, topic /b message #7 (bag time 1.000..2.000 s)``: what chunk
    ``k`` holds of ``topics`` (None: of all; message numbers per topic counted over the chunks
    before it)."""
    before: dict[int, int] = {}
    for c in chunks[:k]:
        for cid, n in c.channel_count.items():
            before[cid] = before.get(cid, 0) + n
    c = chunks[k]
    parts = []
    others = 0
    for cid, n in sorted(c.channel_count.items(), key=lambda item: names.get(item[0], "")):
        name = names.get(cid, f"channel {cid}")
        if topics is not None and name not in topics:
            others += 1
            continue
        first = before.get(cid, 0)
        numbers = f"message #{first}" if n == 1 else f"messages #{first}..#{first + n - 1}"
        parts.append(f"topic {name} {numbers}")
    if others:
        parts.append(f"{others} other topic{'s' if others > 1 else ''}")
    return f"{', '.join(parts) or 'no messages'} (bag time {c.message_start_time / 1e9:.3f}.." \
           f"{c.message_end_time / 1e9:.3f} s)"
