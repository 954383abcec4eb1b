"""Ouster captures: a pcap file of the sensor's UDP traffic with its metadata JSON beside it.

Ouster Studio and ``ouster-cli ... save`` write ``NAME.pcap`` and ``NAME.json``; the JSON (the
sensor's metadata, :mod:`rainfall_core.io.ouster`) says how to read the packets, so a capture is
an Ouster capture when ``NAME.json`` is there (or when a live replay names one:
``pcap:FILE?metadata=M.json``). Such a capture reads like a bag with one cloud topic
(``io.bags`` hands ``.pcap`` paths with a sidecar here): ``inspect``, ``features``, ``serve``.

Lidar packets of 3-25 kB travel as IPv4 **fragments** at the usual 1500-byte MTU, and captures keep
them so: datagrams are reassembled here (whole ones taken straight from numpy views, fragments
collected by source and IP id, in bounded memory). Datagrams of the metadata's lidar packet size
are the lidar packets (any port: the sensor's destination port is configurable); IMU packets and
anything else are counted as other traffic.

One pass builds the **index** (per frame: time, byte span, packets, frame id; the refused packets;
the damaged places of ``io.pcap.CaptureBlocks``), cached by file and metadata identity under the
cache root like the Velodyne index. Damage and refused packets stop a read with the file, byte
offset and record number unless it is tolerant (``--allow-partial``). A capture whose packets do
not match its metadata (another sensor, another profile, a Velodyne capture) is one error naming
both files.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from rainfall_core.errors import BagError
from rainfall_core.io.frame import Frame, ReadLoss
from rainfall_core.io.ouster import REASONS, OusterMetadata, decode_packets, load_metadata, packet_checks, packet_dtype
from rainfall_core.io.pcap import CaptureBlocks, PcapDamageError, PcapHeader, read_header, scan_records
from rainfall_core.io.pcap_index import (
    CaptureIndex,
    _max_range,
    check_damage,
    checked,
    damage_fields,
    damage_problems,
    in_span,
    indexed_frame_at,
    indexed_frames,
)

#: Bumped when the index layout or its rules change.
INDEX_VERSION = 1
#: Fragmented datagrams waiting for their other pieces (older ones are dropped as lost).
MAX_PENDING_DATAGRAMS = 512


def sidecar_metadata(path: str | os.PathLike[str]) -> Path | None:
    """``NAME.json`` beside ``NAME.pcap`` if it exists."""
    p = Path(path).with_suffix(".json")
    return p if p.is_file() else None


def is_ouster_capture(path: str | os.PathLike[str]) -> bool:
    return sidecar_metadata(path) is not None


def capture_metadata(path: str | os.PathLike[str], metadata: str | os.PathLike[str] | None = None) -> OusterMetadata:
    """The metadata of a capture: ``metadata`` if given, else its sidecar (BagError if neither)."""
    m = Path(metadata) if metadata is not None else sidecar_metadata(path)
    if m is None:
        raise BagError(f"{path}: an Ouster capture needs its metadata JSON ({Path(path).with_suffix('.json').name} "
                       "beside it, as Ouster Studio saves it, or pcap:FILE?metadata=M.json)")
    return load_metadata(m)


def write_metadata_file(path: str | os.PathLike[str], meta: OusterMetadata) -> Path:
    """Write ``meta`` as the sensor's metadata JSON (atomically)."""
    from rainfall_core.fileio import atomic_write_text
    from rainfall_core.io.ouster import metadata_dict

    p = Path(path)
    atomic_write_text(p, json.dumps(metadata_dict(meta), indent=2) + "\n")
    return p


#: The Ethernet MTU Ouster captures are written with (their lidar packets then travel as fragments).
CAPTURE_MTU = 1500


# ---------------------------------------------------------------------------------------------
# Datagrams (IPv4 reassembly)


@dataclass
class Datagram:
    """A UDP datagram of the capture: capture time, destination port, payload and the byte span
    of the records that carried it (first fragment's record start, last fragment's record end)."""

    t_s: float
    port: int
    payload: bytes
    start: int
    end: int


@dataclass
class _Pending:
    t_s: float
    start: int
    end: int
    pieces: dict[int, bytes] = field(default_factory=dict)
    total: int | None = None


def _ip_layout(h: PcapHeader) -> tuple[int, int | None]:
    return 16 + h.l2, (16 + h.ethertype_at if h.ethertype_at is not None else None)


class _Reassembler:
    """Datagrams out of record runs (``io.pcap.scan_records``), fragments joined across blocks."""

    def __init__(self, h: PcapHeader) -> None:
        self.h = h
        self.pending: OrderedDict[tuple[bytes, bytes, int], _Pending] = OrderedDict()
        self.other = 0
        self.dropped = 0

    def datagrams(self, buf: np.ndarray, base: int, runs) -> Iterator[Datagram]:
        ip0, et_at = _ip_layout(self.h)
        frac = self.h.frac_s
        big = self.h.endian == ">"
        for start, size, count in runs:
            for k in range(count):
                rec = start + k * size
                cap = size - 16
                sec = int.from_bytes(buf[rec:rec + 4].tobytes(), "big" if big else "little")
                sub = int.from_bytes(buf[rec + 4:rec + 8].tobytes(), "big" if big else "little")
                t = sec + sub * frac
                ip = ip0
                if et_at is not None:
                    et = int(buf[rec + et_at]) << 8 | int(buf[rec + et_at + 1])
                    if et == 0x8100:
                        ip += 4
                        et = int(buf[rec + et_at + 4]) << 8 | int(buf[rec + et_at + 5])
                    if et != 0x0800:
                        self.other += 1
                        continue
                if 16 + cap < ip + 20 or int(buf[rec + ip]) >> 4 != 4 or int(buf[rec + ip + 9]) != 17:
                    self.other += 1
                    continue
                ihl = (int(buf[rec + ip]) & 0x0F) * 4
                total = int(buf[rec + ip + 2]) << 8 | int(buf[rec + ip + 3])
                ident = int(buf[rec + ip + 4]) << 8 | int(buf[rec + ip + 5])
                flags = int(buf[rec + ip + 6]) << 8 | int(buf[rec + ip + 7])
                more, offset = bool(flags & 0x2000), (flags & 0x1FFF) * 8
                body = buf[rec + ip + ihl:rec + min(ip + total, 16 + cap)].tobytes()
                span = (base + rec, base + rec + size)
                if not more and offset == 0:
                    d = self._udp(body, t, *span)
                    if d is not None:
                        yield d
                    continue
                key = (buf[rec + ip + 12:rec + ip + 16].tobytes(), buf[rec + ip + 16:rec + ip + 20].tobytes(), ident)
                p = self.pending.get(key)
                if p is None:
                    p = self.pending[key] = _Pending(t, span[0], span[1])
                    while len(self.pending) > MAX_PENDING_DATAGRAMS:
                        self.pending.popitem(last=False)
                        self.dropped += 1
                p.pieces[offset] = body
                p.start, p.end = min(p.start, span[0]), max(p.end, span[1])
                if not more:
                    p.total = offset + len(body)
                if p.total is not None and sum(len(b) for b in p.pieces.values()) >= p.total:
                    data = b"".join(p.pieces[o] for o in sorted(p.pieces))
                    del self.pending[key]
                    if len(data) == p.total:
                        d = self._udp(data, p.t_s, p.start, p.end)
                        if d is not None:
                            yield d
                    else:
                        self.dropped += 1

    def _udp(self, body: bytes, t: float, start: int, end: int) -> Datagram | None:
        if len(body) < 8:
            self.other += 1
            return None
        port = body[2] << 8 | body[3]
        length = body[4] << 8 | body[5]
        return Datagram(t, port, body[8:max(8, min(length, len(body)))], start, end)


def iter_datagrams(path: str | os.PathLike[str], *, blocks: CaptureBlocks | None = None, start: int = 24,
                   stop: int | None = None) -> Iterator[Datagram]:
    """Every UDP datagram of a capture (fragments reassembled), in capture order."""
    b = blocks if blocks is not None else CaptureBlocks(Path(path))
    r = _Reassembler(b.h)
    try:
        for buf, base, runs in b.blocks(start, stop):
            yield from r.datagrams(buf, base, runs)
    finally:
        if blocks is None:
            b.close()


# ---------------------------------------------------------------------------------------------
# The index


@dataclass(kw_only=True)
class OusterIndex(CaptureIndex):
    """What one pass over an Ouster capture tells (:class:`rainfall_core.io.pcap_index.CaptureIndex`),
    with the sensor's metadata and each frame's ``frame_id`` (F,); ``refused_code`` is one of
    ``io.ouster.REASONS`` or 20 + the stream's reasons."""

    meta: OusterMetadata
    frame_id: np.ndarray

    ARRAYS: ClassVar[tuple[str, ...]] = (*CaptureIndex.ARRAYS, "frame_id")

    @property
    def fmt(self) -> OusterMetadata:
        return self.meta

    @classmethod
    def from_arrays(cls, meta: OusterMetadata, a: dict[str, np.ndarray]) -> OusterIndex:
        return cls(meta=meta, **cls.fields_of(a))

    def problems(self, path, start_s: float | None = None, stop_s: float | None = None) -> list[tuple[int, str]]:
        """``(frames lost, note)`` of the damaged places and refused packets in ``[start_s, stop_s)``."""
        out = damage_problems(path, self, start_s, stop_s)
        m = in_span(self.refused_t_s, start_s, stop_s)
        if m.any():
            first = int(np.flatnonzero(m)[0])
            n = int(m.sum())
            out.append((max(1, int(np.ceil(n / self.meta.packets_per_frame))),
                        f"{path}: {n} lidar packet(s) refused ({_reason(int(self.refused_code[first]))}, ...), the "
                        f"first at byte {int(self.refused[first])}"))
        return out

    def check(self, path) -> None:
        """Raise :class:`PcapDamageError` for the first damaged place or refused packet."""
        check_damage(path, self)
        if len(self.refused):
            raise PcapDamageError(f"{path}: the lidar packet at byte {int(self.refused[0])} is refused "
                                  f"({_reason(int(self.refused_code[0]))})"
                                  f"{f', and {len(self.refused) - 1} more' if len(self.refused) > 1 else ''}; "
                                  "rainfall features --allow-partial reads on past it")


_STREAM_REASONS = {21: "frame id off the stream", 22: "more packets than a frame holds"}


def _reason(code: int) -> str:
    return REASONS.get(code) or _STREAM_REASONS.get(code, "refused")


def _identity(path: Path, meta: OusterMetadata) -> tuple:
    st = path.stat()
    mkey = hashlib.sha256(json.dumps({"s": meta.source, "d": meta.describe(), "sn": meta.prod_sn,
                                      "i": meta.init_id, "a": meta.altitude_deg.tolist(),
                                      "z": meta.azimuth_deg.tolist()}).encode()).hexdigest()[:16]
    return str(path.resolve()), st.st_size, st.st_mtime_ns, mkey


_INDEXES: OrderedDict[tuple, OusterIndex] = OrderedDict()
_LOCK = threading.Lock()


def ouster_index(path: str | os.PathLike[str], meta: OusterMetadata | None = None) -> OusterIndex:
    """The index of an Ouster capture (memory, else the disk cache, else one pass)."""
    from rainfall_core.cachefile import cache_root, load_arrays, store_arrays

    p = Path(path)
    meta = meta if meta is not None else capture_metadata(p)
    ident = _identity(p, meta)
    with _LOCK:
        hit = _INDEXES.get(ident)
        if hit is not None:
            _INDEXES.move_to_end(ident)
            return hit
    key = hashlib.sha256(json.dumps([INDEX_VERSION, *ident]).encode()).hexdigest()[:20]
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in p.name)
    cache = cache_root() / "pcap-index" / f"ouster-{safe}-{key}.npz"
    arrays = load_arrays(cache, OusterIndex.saved_names())
    index = OusterIndex.from_arrays(meta, arrays) if arrays is not None else None
    if index is None:
        index = build_index(p, meta)
        store_arrays(cache, index.arrays())
    with _LOCK:
        _INDEXES[ident] = index
        while len(_INDEXES) > 16:
            _INDEXES.popitem(last=False)
    return index


def build_index(path: str | os.PathLike[str], meta: OusterMetadata) -> OusterIndex:
    """One pass over an Ouster capture: its frames, refused packets and damaged places."""
    from rainfall_core.io.ouster_decoder import FrameClock, OusterStream

    p = Path(path)
    b = CaptureBlocks(p)
    stream = OusterStream(meta)
    clock = FrameClock()
    dtype = packet_dtype(meta)
    frames: list[tuple[float, int, int, int, int]] = []
    refused: list[tuple[int, int, float]] = []
    sizes: dict[int, int] = {}
    n_lidar = 0
    first_t: list[float] = []

    def close(closed, tags) -> None:
        t0 = tags[0][0]
        frames.append((clock.time(stream.frame_ts, t0), tags[0][1], tags[-1][2], len(closed), int(stream.done or 0)))

    try:
        r = _Reassembler(b.h)
        for buf, base, runs in b.blocks():
            for d in r.datagrams(buf, base, runs):
                if len(d.payload) != meta.packet_bytes:
                    sizes[len(d.payload)] = sizes.get(len(d.payload), 0) + 1
                    continue
                n_lidar += 1
                code = int(packet_checks(np.frombuffer(d.payload, dtype=dtype, count=1), meta)[0])
                if code:
                    refused.append((d.start, code, d.t_s))
                    continue
                if not first_t:
                    first_t.append(d.t_s)
                verdict, closed = stream.add(d.payload, tag=(d.t_s, d.start, d.end))
                if verdict is not None and not verdict.startswith("reordered"):
                    refused.append((d.start, 21 if "frame id" in verdict else 22, d.t_s))
                if closed is not None:
                    close(closed, stream.closed_tags)
        rest = stream.finish()
        if rest is not None:
            close(rest, stream.closed_tags)
    finally:
        b.close()
    if n_lidar == 0:
        common = sorted(sizes.items(), key=lambda kv: -kv[1])[:3]
        seen = ", ".join(f"{n} of {s} bytes" for s, n in common) or "none"
        velodyne = " (Velodyne data packets: this is no Ouster capture)" if 1206 in sizes else ""
        raise BagError(f"{p}: no lidar packets of {meta.packet_bytes} bytes, the size {meta.where()} gives for "
                       f"{meta.describe()}; the capture's datagrams: {seen}{velodyne}")
    if refused and len(refused) == n_lidar:
        c = refused[0][1]
        raise BagError(f"{p}: every lidar packet is refused ({_reason(c)}): {meta.where()} does not describe the "
                       "sensor that recorded it")
    f = np.array(frames, dtype=np.float64).reshape(-1, 5)
    rf = np.array(refused, dtype=np.float64).reshape(-1, 3)
    return OusterIndex(
        meta=meta, t_s=f[:, 0].copy(), start=f[:, 1].astype(np.int64), end=f[:, 2].astype(np.int64),
        packets=f[:, 3].astype(np.int64), frame_id=f[:, 4].astype(np.int64),
        refused=rf[:, 0].astype(np.int64), refused_code=rf[:, 1].astype(np.int8), refused_t_s=rf[:, 2].copy(),
        **damage_fields(b.damage, lambda offset: _time_before(f, offset)),
        counts={"records": b.records, "lidar_packets": n_lidar, "other_datagrams": int(sum(sizes.values())),
                "other_records": r.other, "fragments_dropped": r.dropped, "refused": len(refused),
                "truncated_end": b.truncated_end, "lost": stream.lost, "reordered": stream.reordered,
                "gaps": stream.gaps})


def _time_before(frames: np.ndarray, offset: int) -> float:
    if not len(frames):
        return 0.0
    i = max(int(np.searchsorted(frames[:, 1], offset, "right")) - 1, 0)
    return float(frames[i, 0])


# ---------------------------------------------------------------------------------------------
# Frames (io.bags hands Ouster captures here)


def _frame_packets(f, index: OusterIndex, i: int, h: PcapHeader) -> np.ndarray:
    """The accepted lidar packets of frame ``i`` (``packet_dtype`` records), one read of its span."""
    meta = index.meta
    start, end = int(index.start[i]), int(index.end[i])
    buf = np.frombuffer(os.pread(f.fileno(), end - start, start), np.uint8)
    runs, _, _ = scan_records(buf, 0, h)
    r = _Reassembler(h)
    lo, hi = np.searchsorted(index.refused, [start, end]) if len(index.refused) else (0, 0)
    refused = set((index.refused[lo:hi]).tolist())
    want = int(index.frame_id[i])
    dtype = packet_dtype(meta)
    keep = []
    for d in r.datagrams(buf, start, runs):
        if len(d.payload) != meta.packet_bytes or d.start in refused:
            continue
        pk = np.frombuffer(d.payload, dtype=dtype, count=1)
        fid = int(pk["columns"]["frame_id"][0, 0]) if meta.profile.legacy else int(pk["frame_id"][0])
        if fid == want:
            keep.append(d.payload)
    return np.frombuffer(b"".join(keep), dtype=dtype)


class _FrameReader:
    def __init__(self, path: Path, index: OusterIndex, bounds=None) -> None:
        from rainfall_core.io.ouster import xyz_lut

        self.index = index
        self.lut = xyz_lut(index.meta)
        self.max_range_m = _max_range(bounds)
        self.f = open(path, "rb")
        self.h = read_header(path, self.f)

    def close(self) -> None:
        self.f.close()

    def __call__(self, i: int) -> np.ndarray:
        pk = _frame_packets(self.f, self.index, i, self.h)
        return decode_packets(pk, self.index.meta, self.lut, max_range_m=self.max_range_m)


def checked_index(path, *, loss: ReadLoss | None = None, start_s: float | None = None,
                  stop_s: float | None = None) -> OusterIndex:
    """The index; damage raises :class:`PcapDamageError` unless ``loss`` is given (then filled)."""
    return checked(ouster_index(path), path, loss=loss, start_s=start_s, stop_s=stop_s)


def iter_pcap_frames(path, start_s: float | None = None, stop_s: float | None = None, *, bounds=None,
                     select: Callable[[float], bool] | None = None, loss: ReadLoss | None = None):
    """``io.bags.Frame`` of every frame with ``start_s <= t < stop_s`` (like ``io.bags.iter_clouds``)."""
    p = Path(path)
    index = checked_index(p, loss=loss, start_s=start_s, stop_s=stop_s)
    reader = _FrameReader(p, index, bounds)
    try:
        yield from indexed_frames(index, reader, start_s, stop_s, bounds=bounds, select=select)
    finally:
        reader.close()


def pcap_frame_times_ns(path) -> np.ndarray:
    return ouster_index(path).times_ns


def read_pcap_frame_at(path, t_ns: int, *, bounds=None) -> Frame:
    p = Path(path)
    index = checked_index(p)
    reader = _FrameReader(p, index, bounds)
    try:
        return indexed_frame_at(p, index, reader, t_ns, bounds)
    finally:
        reader.close()
