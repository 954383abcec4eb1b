"""Velodyne pcap recordings (what VeloView and tcpdump write): writing them and reading them fast.

A pcap file (libpcap format) of the sensor's UDP traffic: data packets (1206 bytes, port 2368),
position packets (512 bytes, port 8308). ``PcapWriter`` writes one with ``dpkt``.

Reading never runs Python per packet: the file is read in large blocks and its records are
walked with numpy (runs of equal-sized records at a time, :func:`scan_records`), the UDP payloads
found by their Ethernet/IPv4/UDP headers in bulk (:func:`run_fields`). ``iter_udp`` hands the
packets one by one to a live replay; ``io.pcap_index`` builds the index of a capture from the
same scan and reads a capture as a recording (like a bag).

**Damage.** A record header that cannot be right (a capture length of 0 or over 256 kB, a
microsecond field over a second) in the middle of the file is noted with its byte offset and
record number and the scan goes on at the next plausible record (three in a row); only a last
record cut short is the normal end of a killed capture.
"""

from __future__ import annotations

import os
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rainfall_core.errors import BagError
from rainfall_core.io.velodyne import (
    DATA_PORT,
    PACKET_BYTES,
    PRODUCT_IDS,
    PacketFormat,
)

PCAP_SUFFIXES = (".pcap", ".pcapng")
SENSOR_IP = "192.168.1.201"   # Velodyne factory address (written into the files' IP headers only)
HOST_IP = "255.255.255.255"   # the sensors broadcast
#: Cloud topic name a pcap recording answers to (any topic name is accepted).
PCAP_TOPIC = "/velodyne_points"
#: Bytes read at a time when a capture is scanned.
BLOCK_BYTES = 8 * 2**20
#: Largest record a capture may hold (libpcap's own maximum snapshot length).
MAX_RECORD_BYTES = 262144
#: (magic as read little-endian) -> (byte order, seconds per unit of the sub-second field)
_MAGICS = {0xA1B2C3D4: ("<", 1e-6), 0xD4C3B2A1: (">", 1e-6), 0xA1B23C4D: ("<", 1e-9), 0x4D3CB2A1: (">", 1e-9)}
#: Link types read: Ethernet, Linux cooked capture, raw IPv4 -> bytes before the IP header and
#: where the EtherType is (None: raw IP).
_LINKS = {1: (14, 12), 113: (16, 14), 101: (0, None), 228: (0, None)}


def is_pcap(path: str | os.PathLike[str]) -> bool:
    return Path(path).suffix.lower() in PCAP_SUFFIXES


class PcapDamageError(BagError):
    """A capture damaged in the middle: names the file, the byte offset and the record number."""


class PcapWriter:
    """Writes UDP packets as a libpcap file (Ethernet/IPv4/UDP frames), atomically: the file
    appears on ``close`` and nothing is left on an error (context manager).

    The Ethernet/IP/UDP headers of one payload size are built once with ``dpkt`` and reused, so
    writing a VLS-128's 18,000 packets per second costs a struct.pack each.
    """

    def __init__(self, path: str | os.PathLike[str], *, mtu: int | None = None) -> None:
        """``mtu``: split datagrams larger than this (IP packet bytes) into IPv4 fragments, as a
        capture on a 1500-byte Ethernet link holds an Ouster sensor's lidar packets."""
        import dpkt
        self._dpkt = dpkt
        self.mtu = mtu
        self._ip_id = 0
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._f = open(self._tmp, "wb")
        # libpcap global header: magic, v2.4, tz 0, sigfigs 0, snaplen, Ethernet.
        self._f.write(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, dpkt.pcap.DLT_EN10MB))
        self._headers: dict[tuple[int, int], bytes] = {}
        self.count = 0
        self.bytes = 24

    def _header(self, size: int, port: int) -> bytes:
        key = (size, port)
        if key not in self._headers:
            dpkt = self._dpkt
            udp = dpkt.udp.UDP(sport=port, dport=port, data=b"\0" * size)
            udp.ulen = len(udp)
            udp.sum = 0  # optional in IPv4; the payload varies, the header is reused
            ip = dpkt.ip.IP(src=socket.inet_aton(SENSOR_IP), dst=socket.inet_aton(HOST_IP), p=dpkt.ip.IP_PROTO_UDP,
                            ttl=64, data=udp)
            ip.len = len(ip)
            eth = dpkt.ethernet.Ethernet(src=b"\x60\x76\x88\x00\x00\x01", dst=b"\xff" * 6,
                                         type=dpkt.ethernet.ETH_TYPE_IP, data=ip)
            frame = bytes(eth)
            self._headers[key] = frame[:len(frame) - size]
        return self._headers[key]

    def write(self, t_s: float, payload: bytes, port: int = DATA_PORT) -> None:
        sec = int(t_s)
        usec = int(round((t_s - sec) * 1e6))
        if usec >= 1_000_000:
            sec, usec = sec + 1, usec - 1_000_000
        if self.mtu is not None and 28 + len(payload) > self.mtu:
            for frame in self._fragments(payload, port):
                self._record(sec, usec, frame)
            return
        self._record(sec, usec, self._header(len(payload), port), payload)

    def _record(self, sec: int, usec: int, head: bytes, payload: bytes = b"") -> None:
        n = len(head) + len(payload)
        self._f.write(struct.pack("<IIII", sec, usec, n, n))
        self._f.write(head)
        self._f.write(payload)
        self.count += 1
        self.bytes += 16 + n

    def _fragments(self, payload: bytes, port: int) -> list[bytes]:
        """Ethernet frames of the IPv4 fragments of one UDP datagram (8-byte aligned pieces)."""
        assert self.mtu is not None
        udp = struct.pack(">HHHH", port, port, 8 + len(payload), 0) + payload
        step = (self.mtu - 20) // 8 * 8
        self._ip_id = (self._ip_id + 1) & 0xFFFF
        eth = b"\xff" * 6 + b"\x60\x76\x88\x00\x00\x01" + b"\x08\x00"
        src, dst = socket.inet_aton(SENSOR_IP), socket.inet_aton(HOST_IP)
        out = []
        for off in range(0, len(udp), step):
            piece = udp[off:off + step]
            flags = (0x2000 if off + step < len(udp) else 0) | (off // 8)
            head = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(piece), self._ip_id, flags, 64, 17, 0, src, dst)
            head = head[:10] + struct.pack(">H", _ip_checksum(head)) + head[12:]
            out.append(eth + head + piece)
        return out

    def close(self) -> None:
        self._f.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._f.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> PcapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _ip_checksum(header: bytes) -> int:
    total = sum(struct.unpack(f">{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


@dataclass
class PcapStats:
    """Counters of a pcap read: packets by kind, refused ones and why (last reason), damage."""

    data_packets: int = 0
    position_packets: int = 0
    other_packets: int = 0
    rejected: int = 0
    last_error: str | None = None
    truncated_end: bool = False
    damage: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class PcapHeader:
    endian: str
    frac_s: float
    link: int
    l2: int
    ethertype_at: int | None


def read_header(path: Path, f) -> PcapHeader:
    head = f.read(24)
    if len(head) < 24:
        raise BagError(f"{path}: not a pcap file (shorter than its 24-byte header)")
    magic = int.from_bytes(head[:4], "little")
    if magic == 0x0A0D0D0A:
        raise BagError(f"{path}: a pcapng file; convert it to pcap first (editcap -F pcap {path.name} out.pcap)")
    if magic not in _MAGICS:
        raise BagError(f"{path}: not a pcap file (magic 0x{magic:08X})")
    endian, frac = _MAGICS[magic]
    link = struct.unpack(endian + "I", head[20:24])[0] & 0x0FFFFFFF
    if link not in _LINKS:
        raise BagError(f"{path}: link type {link} is not read (Ethernet, Linux cooked or raw IPv4 captures are)")
    l2, et = _LINKS[link]
    return PcapHeader(endian, frac, link, l2, et)


def _header_view(buf: np.ndarray, start: int, size: int, count: int, h: PcapHeader) -> np.ndarray:
    """The 16-byte record headers of ``count`` records of ``size`` bytes from ``start`` (a view)."""
    u4 = h.endian + "u4"
    dt = np.dtype({"names": ["sec", "frac", "cap", "orig"], "formats": [u4] * 4, "offsets": [0, 4, 8, 12],
                   "itemsize": 16})
    return np.ndarray((count,), dt, buf, start, (size,))


def scan_records(buf: np.ndarray, start: int, h: PcapHeader) -> tuple[list[tuple[int, int, int]], int, bool]:
    """The records in ``buf`` from ``start`` as runs ``(offset, size, count)`` of back-to-back
    records of one size: ``(runs, end, bad)``.

    ``end`` is where the scan stopped: the first record that does not fit in ``buf`` (read more,
    or the file's end), or, with ``bad`` True, a record header that cannot be right. A run is
    checked at once (a capture is mostly one packet size), so this costs a few numpy operations
    per run, not per record.
    """
    n = len(buf)
    runs = []
    pos = start
    bad = False
    limit = round(1.0 / h.frac_s)
    while pos + 16 <= n:
        v = _header_view(buf, pos, 16, 1, h)[0]
        cap, orig, frac = int(v["cap"]), int(v["orig"]), int(v["frac"])
        if not (0 < cap <= MAX_RECORD_BYTES and orig >= cap and frac < limit):
            bad = True
            break
        size = 16 + cap
        k_max = (n - pos) // size
        if k_max == 0:
            break
        hv = _header_view(buf, pos, size, k_max, h)
        same = (hv["cap"] == cap) & (hv["orig"] >= cap) & (hv["frac"] < limit)
        k = k_max if same.all() else max(int(np.argmin(same)), 1)
        runs.append((pos, size, k))
        pos += k * size
    return runs, pos, bad


def _plausible(buf: np.ndarray, at: np.ndarray, h: PcapHeader) -> np.ndarray:
    """Whether record headers at ``at`` (offsets) can be right (the rule of :func:`scan_records`)."""
    def u32(off):
        b = [buf[at + off + k].astype(np.uint32) for k in range(4)]
        return (b[0] | (b[1] << 8) | (b[2] << 16) | (b[3] << 24)) if h.endian == "<" else \
            (b[3] | (b[2] << 8) | (b[1] << 16) | (b[0] << 24))

    cap, orig, frac = u32(8), u32(12), u32(4)
    return (cap > 0) & (cap <= MAX_RECORD_BYTES) & (orig >= cap) & (frac < round(1.0 / h.frac_s))


def _u32_at(buf: np.ndarray, at: int, endian: str) -> int:
    return int.from_bytes(buf[at:at + 4].tobytes(), "little" if endian == "<" else "big")


#: Bytes searched at a time for the next plausible record after a damaged one.
RESYNC_WINDOW = 2**20


def _resync(buf: np.ndarray, start: int, h: PcapHeader, last_sec: int | None) -> int | None:
    """The first offset from ``start`` where three plausible record headers follow each other
    (the first within a minute of ``last_sec``), or None in ``buf``."""
    n = len(buf)
    for lo in range(start, max(n - 16, start), RESYNC_WINDOW):
        at = np.arange(lo, min(n - 16, lo + RESYNC_WINDOW), dtype=np.int64)
        ok = _plausible(buf, at, h)
        if last_sec is not None:
            sec = [buf[at + k].astype(np.int64) for k in range(4)]
            sec_v = (sec[0] | (sec[1] << 8) | (sec[2] << 16) | (sec[3] << 24)) if h.endian == "<" else \
                (sec[3] | (sec[2] << 8) | (sec[1] << 16) | (sec[0] << 24))
            ok &= np.abs(sec_v - last_sec) <= 60
        for c in at[ok]:
            pos, good = int(c), 0
            while good < 3 and pos + 16 <= n and _plausible(buf, np.array([pos]), h)[0]:
                pos += 16 + _u32_at(buf, pos + 8, h.endian)
                good += 1
            if good == 3 or (good and pos + 16 > n):
                return int(c)
    return None


@dataclass
class RecordRun:
    """Records of one run (see :func:`scan_records`) with their UDP payloads: capture time ``t``
    (count,), payload offset in the buffer ``pay`` (count,) and length ``length`` (one for the
    run, 0 where a record is no IPv4/UDP packet of the run's layout), destination ``port``."""

    start: int
    size: int
    count: int
    t: np.ndarray
    pay: np.ndarray
    length: np.ndarray
    port: np.ndarray


def _layout(buf: np.ndarray, rec: int, size: int, h: PcapHeader) -> tuple[int, int, int, int | None, int] | None:
    """``(payload offset in the record, payload length, IP header offset, EtherType offset,
    IHL byte)`` of the record at ``rec`` if it is an IPv4/UDP packet, else None."""
    ip = 16 + h.l2
    et_at = None
    if h.ethertype_at is not None:
        et_at = 16 + h.ethertype_at
        if size < et_at + 2:
            return None
        et = int(buf[rec + et_at]) << 8 | int(buf[rec + et_at + 1])
        if et == 0x8100:
            et_at += 4
            ip += 4
            if size < et_at + 2:
                return None
            et = int(buf[rec + et_at]) << 8 | int(buf[rec + et_at + 1])
        if et != 0x0800:
            return None
    if size < ip + 28:
        return None
    ver_ihl = int(buf[rec + ip])
    ihl = (ver_ihl & 0x0F) * 4
    if ver_ihl >> 4 != 4 or ihl < 20 or int(buf[rec + ip + 9]) != 17 or size < ip + ihl + 8:
        return None
    udp = ip + ihl
    length = (int(buf[rec + udp + 4]) << 8 | int(buf[rec + udp + 5])) - 8
    length = min(length, size - (udp + 8))
    if length < 0:
        return None
    return udp + 8, length, ip, et_at, ver_ihl


def run_fields(buf: np.ndarray, start: int, size: int, count: int, h: PcapHeader) -> RecordRun:
    """Capture times and UDP payloads of a run, from strided views (no loop over records): the
    layout of the run's first record, checked in every record (EtherType, IP version/IHL,
    protocol, UDP length; a record that differs counts as no UDP packet)."""
    hv = _header_view(buf, start, size, count, h)
    t = hv["sec"].astype(np.float64) + hv["frac"].astype(np.float64) * h.frac_s
    lay = _layout(buf, start, size, h)
    if lay is None:
        zero = np.zeros(count, np.int64)
        return RecordRun(start, size, count, t, zero, zero, zero)
    po, pl, ip, et_at, ver_ihl = lay
    names, fmts, offs = ["vi", "proto", "ulen", "port"], ["u1", "u1", ">u2", ">u2"], [ip, ip + 9, po - 4, po - 6]
    if et_at is not None:
        names, fmts, offs = names + ["et"], fmts + [">u2"], offs + [et_at]
    v = np.ndarray((count,), np.dtype({"names": names, "formats": fmts, "offsets": offs, "itemsize": po}),
                   buf, start, (size,))
    ok = (v["vi"] == ver_ihl) & (v["proto"] == 17) & (v["ulen"] == pl + 8)
    if et_at is not None:
        ok &= v["et"] == 0x0800
    pay = start + po + size * np.arange(count, dtype=np.int64)
    return RecordRun(start, size, count, t, pay, np.where(ok, pl, 0), v["port"].astype(np.int64))


_BLOCK_HEAD = np.dtype({"names": ["bank", "azimuth"], "formats": ["<u2", "<u2"], "offsets": [0, 2], "itemsize": 100})


def packet_view(buf: np.ndarray, run: RecordRun) -> np.ndarray:
    """The block heads, timestamp, return mode and product id of a run's packets (a view)."""
    dt = np.dtype({"names": ["blocks", "stamp", "mode", "pid"], "formats": [(_BLOCK_HEAD, (12,)), "<u4", "u1", "u1"],
                   "offsets": [0, 1200, 1204, 1205], "itemsize": PACKET_BYTES})
    return np.ndarray((run.count,), dt, buf, int(run.pay[0]), (run.size,))


class CaptureBlocks:
    """A capture read block by block, records scanned with numpy; damaged places stepped over."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.f = open(path, "rb")
        except OSError as exc:
            raise BagError(f"{path}: cannot open pcap file: {exc.strerror or exc}") from None
        try:
            self.h = read_header(path, self.f)
        except BaseException:
            self.f.close()
            raise
        self.size = os.fstat(self.f.fileno()).st_size
        self.damage: list[list] = []  # [record number, byte offset, what, bytes skipped]
        self.truncated_end = False
        self.records = 0

    def close(self) -> None:
        self.f.close()

    def blocks(self, start: int = 24, stop: int | None = None, block_bytes: int | None = None
               ) -> Iterator[tuple[np.ndarray, int, list[tuple[int, int, int]]]]:
        """``(buffer, its file offset, record runs in the buffer)`` from byte ``start`` to
        ``stop``; a damaged place is noted in ``damage`` and the scan goes on at the next
        plausible record (three in a row, :func:`_resync`)."""
        stop = self.size if stop is None else min(stop, self.size)
        block_bytes = block_bytes or BLOCK_BYTES
        pos = start
        lost_sync = False
        last_sec: int | None = None
        raw = bytearray(block_bytes)  # one buffer for the whole scan: no page faults per block
        store = np.frombuffer(raw, np.uint8)
        while pos < stop:
            got = os.preadv(self.f.fileno(), [memoryview(raw)[:min(block_bytes, stop - pos)]], pos)
            if not got:
                break
            buf = store[:got]
            at_end = pos + len(buf) >= stop
            begin = 0
            if lost_sync:
                nxt = _resync(buf, 0, self.h, last_sec)
                if nxt is None:
                    if at_end:
                        self.damage[-1][3] = stop - self.damage[-1][1]
                        return
                    pos += max(len(buf) - 64, 1)
                    continue
                begin, lost_sync = nxt, False
                self.damage[-1][3] = pos + nxt - self.damage[-1][1]
            runs, end, bad = scan_records(buf, begin, self.h)
            if runs:
                self.records += sum(r[2] for r in runs)
                r0, size, k = runs[-1]
                last_sec = _u32_at(buf, r0 + size * (k - 1), self.h.endian)
                yield buf, pos, runs
            if bad:
                self.damage.append([self.records + 1, pos + end, self._what(buf, end), 0])
                nxt = _resync(buf, end + 1, self.h, last_sec)
                if nxt is None:
                    lost_sync = True
                    pos += max(len(buf) - 64, end + 1)
                else:
                    self.damage[-1][3] = nxt - end
                    pos += nxt
                continue
            if end < len(buf) and at_end:  # the last record is cut short: a killed capture
                self.truncated_end = stop >= self.size
                return
            pos += end

    def _what(self, buf: np.ndarray, at: int) -> str:
        if at + 16 > len(buf):
            return "header cut short"
        cap = _u32_at(buf, at + 8, self.h.endian)
        orig = _u32_at(buf, at + 12, self.h.endian)
        frac = _u32_at(buf, at + 4, self.h.endian)
        if cap == 0:
            return "a capture length of 0"
        if cap > MAX_RECORD_BYTES:
            return f"a capture length of {cap:,} bytes"
        if orig < cap:
            return f"original length {orig} below the capture length {cap}"
        return f"a sub-second field of {frac}"


def iter_udp(path: str | os.PathLike[str], stats: PcapStats | None = None) -> Iterator[tuple[float, int, bytes]]:
    """``(capture time s, UDP destination port, payload)`` of every UDP packet in a pcap file.

    Raises :class:`BagError` naming the file when it is no pcap file; a truncated last record ends
    the iteration (what a killed tcpdump leaves); damaged places are stepped over and noted in
    ``stats.damage`` (file, byte offset, record number, what).
    """
    stats = stats if stats is not None else PcapStats()
    b = CaptureBlocks(Path(path))
    try:
        seen = 0
        for buf, _base, runs in b.blocks():
            for run in (run_fields(buf, *r, b.h) for r in runs):
                stats.other_packets += int((run.length == 0).sum())
                for i in np.flatnonzero(run.length):
                    a = int(run.pay[i])
                    yield float(run.t[i]), int(run.port[i]), buf[a:a + int(run.length[i])].tobytes()
            while seen < len(b.damage):
                n, off, what, _skipped = b.damage[seen]
                stats.damage.append(f"{path}: record #{n} at byte {off} is damaged ({what}); skipped to the next "
                                    "plausible record")
                stats.last_error = stats.damage[-1]
                seen += 1
        stats.truncated_end = b.truncated_end
        if b.truncated_end:
            stats.last_error = stats.last_error or "truncated record at the end of the file"
    finally:
        b.close()


def detect_format(path: str | os.PathLike[str], *, max_packets: int = 2000) -> PacketFormat:
    """The sensor model of a pcap recording, from the first data packets' product id byte."""
    seen = 0
    for _t, _port, data in iter_udp(path):
        if len(data) == PACKET_BYTES:
            fmt = PRODUCT_IDS.get(data[-1])
            if fmt is not None:
                return fmt
        seen += 1
        if seen >= max_packets:
            break
    raise BagError(f"{path}: no VLS-128 or VLP-32C data packets (1206 bytes, product id 0xA1/0x28) "
                   f"in the first {seen} packets; an Ouster capture needs its metadata JSON "
                   f"({Path(path).with_suffix('.json').name} beside it, or pcap:FILE?metadata=M.json)")


