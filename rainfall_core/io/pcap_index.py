"""The index of a pcap capture, and a capture read as a recording (like a bag).

One pass over a capture (``io.pcap``'s block scan) checks its data packets in bulk (block ids,
azimuths, timestamps: ``io.velodyne.check_packet``'s rules; then against their neighbours in the
stream: ``io.velodyne.StreamCheck``'s) and builds the **index**: every revolution's byte span,
time and packet count, the refused packets and the damaged places, in bounded memory (block by
block). It is cached by file identity (path, size, modification time) under the project's cache
root (``<cache>/pcap-index/``), so a second look at a 14.5 GB capture reads a few kB.

As a recording of a session manifest (``bag = "lidar.pcap"``), a pcap file reads like a bag with
one cloud topic: ``iter_pcap_frames`` reads a revolution by its span and decodes it in bulk
(``io.packet_batch``; velodyne-decoder for calibrations it does not cover), only the points within
the crop box's reach; the model comes from the packets' product id byte, frame time = the
revolution's first packet time from the packets' own timestamps on the hour of the position
packets (the capture time when there are none). Damaged places or refused packets stop a read
with the file, byte offset and record number (:class:`~rainfall_core.io.pcap.PcapDamageError`)
unless it is tolerant (``--allow-partial``: the loss is recorded).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from rainfall_core.errors import BagError
from rainfall_core.io.frame import Frame, ReadLoss
from rainfall_core.io.pcap import (
    CaptureBlocks,
    PcapDamageError,
    PcapHeader,
    PcapStats,
    packet_view,
    read_header,
    run_fields,
    scan_records,
)
from rainfall_core.io.velodyne import (
    BANK_IDS,
    MAX_BLOCK_STEP,
    MAX_REVOLUTION_S,
    PACKET_BYTES,
    POSITION_PACKET_BYTES,
    PRODUCT_IDS,
    RETURN_MODE_BYTES,
    PacketFormat,
    StreamCheck,
    position_time,
)

#: Bumped when the index layout or the rules behind it change (old cache entries are not read).
INDEX_VERSION = 2


def _packet_checks(pv: np.ndarray, fmt: PacketFormat) -> np.ndarray:
    """(n,) int8 reason codes of data packets (``packet_view``; 0: fine; see ``_REASONS``):
    ``io.velodyne.check_packet`` in bulk."""
    code = np.zeros(len(pv), np.int8)
    allowed = np.array(BANK_IDS if fmt.n_lasers == 128 else BANK_IDS[:1], np.uint16)
    az = pv["blocks"]["azimuth"].astype(np.int32)
    step = (np.diff(az, axis=1)) % 36000
    for c, bad in ((6, (step > MAX_BLOCK_STEP).any(axis=1)), (5, (az >= 36000).any(axis=1)),
                   (4, ~np.isin(pv["blocks"]["bank"], allowed).all(axis=1)), (3, pv["stamp"] >= 3_600_000_000),
                   (2, ~np.isin(pv["mode"], list(RETURN_MODE_BYTES.values()))), (1, pv["pid"] != fmt.product_id)):
        code[bad] = c  # the last assignment wins: the most basic reason is named
    return code


_REASONS = {1: "product id of another model", 2: "unknown return mode byte", 3: "timestamp past the hour",
            4: "a block id that is no Velodyne bank id", 5: "an azimuth over 360 deg",
            6: "azimuth steps of over 1 deg inside the packet", 7: "timestamp or azimuth off the stream",
            8: "reordered (late) packet"}


def _stream_checks(us: np.ndarray, az0: np.ndarray, az1: np.ndarray) -> np.ndarray:
    """(n,) int8: 0 a packet that follows its neighbours, 7 one that does not (both links to its
    neighbours broken: a timestamp or azimuth jump), 8 a late packet (reordered). In bulk, the
    rules of ``io.velodyne.StreamCheck``."""
    n = len(us)
    code = np.zeros(n, np.int8)
    idx = np.arange(n)
    hour = StreamCheck.HOUR_US
    for _ in range(3):
        keep = idx[code == 0]
        if len(keep) < 2:
            break
        dt = (us[keep[1:]].astype(np.int64) - us[keep[:-1]]) % hour
        dt = np.where(dt > hour // 2, dt - hour, dt)
        daz = (az0[keep[1:]].astype(np.int64) - az1[keep[:-1]]) % 36000
        small = (dt > 0) & (dt < 1000)
        rate = float(np.median(daz[small] / dt[small])) if small.sum() >= 10 else None
        good = (dt > 0) & (dt <= StreamCheck.MAX_GAP_S * 1e6)
        if rate is not None:
            near = good & (dt < 0.02e6)
            expected = rate * dt
            off = np.abs((daz - expected + 18000) % 36000 - 18000)
            good &= ~near | (off <= StreamCheck.AZIMUTH_TOL + 0.1 * expected)
        late = (dt < 0) & (dt >= -StreamCheck.REORDER_S * 1e6)
        # A packet is off the stream when neither of its links holds (an outlier breaks both).
        link_prev = np.concatenate([[False], good])
        link_next = np.concatenate([good, [False]])
        if len(keep) >= 2:
            link_prev[0] = link_next[0]
            link_next[-1] = link_prev[-1]
        off_stream = ~link_prev & ~link_next
        is_late = np.concatenate([[False], late]) & ~link_prev
        new = np.where(is_late, 8, np.where(off_stream, 7, 0)).astype(np.int8)
        if not new.any():
            break
        code[keep] = new
    return code


@dataclass(kw_only=True)
class CaptureIndex:
    """The record one pass over a capture leaves, whatever the sensor (the base of
    :class:`PcapIndex` and :class:`rainfall_core.io.ouster_pcap.OusterIndex`). Arrays per frame
    (revolution): ``t_s`` (F,) time of its first packet, ``start``/``end`` (F,) its byte span,
    ``packets`` (F,). ``refused`` (R,) byte offsets of the records of refused data packets,
    ``refused_code`` (R,) why (the reader's reason codes), ``refused_t_s`` (R,) when. ``damage_*``
    (D,): record number, byte offset, time before it and what is wrong with each damaged place;
    the scan went on after each at the next plausible record. ``counts``: what the pass counted."""

    t_s: np.ndarray
    start: np.ndarray
    end: np.ndarray
    packets: np.ndarray
    refused: np.ndarray
    refused_code: np.ndarray
    refused_t_s: np.ndarray
    damage_record: np.ndarray
    damage_offset: np.ndarray
    damage_t_s: np.ndarray
    damage_what: np.ndarray
    damage_skipped: np.ndarray
    counts: dict = field(default_factory=dict)

    #: The numeric arrays saved with the index (``damage_what`` and ``counts`` are saved as text);
    #: a reader's own per-frame arrays are added by its subclass.
    ARRAYS: ClassVar[tuple[str, ...]] = ("t_s", "start", "end", "packets", "refused", "refused_code", "refused_t_s",
                                         "damage_record", "damage_offset", "damage_t_s", "damage_skipped")

    #: Scalars a reader saves beside the arrays (its subclass's fields).
    SCALARS: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def saved_names(cls) -> tuple[str, ...]:
        """The names :meth:`arrays` writes (what a cache file must hold to be read back)."""
        return (*cls.ARRAYS, "damage_what", "counts", *cls.SCALARS)

    @property
    def times_ns(self) -> np.ndarray:
        return np.round(self.t_s * 1e9).astype(np.int64)

    def arrays(self) -> dict[str, np.ndarray]:
        """The index as named arrays (what the index cache file stores)."""
        out = {k: getattr(self, k) for k in self.ARRAYS}
        out["damage_what"] = np.asarray(self.damage_what, dtype=str)
        out["counts"] = np.array(json.dumps(self.counts))
        return out

    @classmethod
    def fields_of(cls, a: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """The constructor's keyword arguments of the common fields, from :meth:`arrays`' output."""
        return {"counts": json.loads(str(a["counts"])), "damage_what": a["damage_what"],
                **{k: a[k] for k in cls.ARRAYS}}


def damage_fields(damage: Sequence[Sequence[Any]], time_at: Callable[[int], float]) -> dict[str, Any]:
    """The ``damage_*`` fields of a :class:`CaptureIndex` from a scan's damaged places
    ((record, byte offset, what, bytes skipped) each) and the time before a byte offset."""
    return {"damage_record": np.array([d[0] for d in damage], np.int64),
            "damage_offset": np.array([d[1] for d in damage], np.int64),
            "damage_t_s": np.array([time_at(d[1]) for d in damage], np.float64),
            "damage_what": np.array([d[2] for d in damage], dtype=str),
            "damage_skipped": np.array([d[3] for d in damage], np.int64)}


@dataclass(kw_only=True)
class PcapIndex(CaptureIndex):
    """What one pass over a Velodyne capture tells (see the module docstring and
    :class:`CaptureIndex`); ``product_id`` names the sensor's packet format, ``refused_code``
    is one of ``_REASONS``."""

    product_id: int

    SCALARS: ClassVar[tuple[str, ...]] = ("product_id",)

    @property
    def fmt(self) -> PacketFormat:
        return PRODUCT_IDS[self.product_id]

    def arrays(self) -> dict[str, np.ndarray]:
        return {**super().arrays(), "product_id": np.array(self.product_id, np.int64)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> PcapIndex:
        return cls(product_id=int(a["product_id"]), **cls.fields_of(a))

    def problems(self, path, start_s: float | None = None, stop_s: float | None = None) -> list[tuple[int, str]]:
        """``(revolutions lost, note)`` of the damaged places and refused packets with time in
        ``[start_s, stop_s)``: a damaged place loses the revolutions its skipped bytes held, the
        refused packets as many revolutions as they would fill (at least one)."""
        out = damage_problems(path, self, start_s, stop_s)
        rev_packets = float(np.median(self.packets)) if len(self.packets) else 1.0
        m = in_span(self.refused_t_s, start_s, stop_s)
        if m.any():
            first = int(np.flatnonzero(m)[0])
            codes = np.bincount(self.refused_code[m].astype(np.int64), minlength=len(_REASONS) + 1)
            why = ", ".join(f"{int(c)} {_REASONS[k]}" for k, c in enumerate(codes) if c and k in _REASONS)
            n = int(m.sum())
            out.append((max(1, int(np.ceil(n / rev_packets))),
                        f"{path}: {n} data packet(s) refused ({why}), the first at byte {int(self.refused[first])}"))
        return out

    def check(self, path) -> None:
        """Raise :class:`PcapDamageError` for the first damaged place or refused packet."""
        check_damage(path, self)
        if len(self.refused):
            c = int(self.refused_code[0])
            raise PcapDamageError(f"{path}: the data packet at byte {int(self.refused[0])} is refused ({_REASONS[c]})"
                                  f"{f', and {len(self.refused) - 1} more' if len(self.refused) > 1 else ''}; "
                                  "rainfall features --allow-partial reads on past it")


def in_span(t: np.ndarray, start_s: float | None, stop_s: float | None) -> np.ndarray:
    """(n,) bool: the times within ``[start_s, stop_s)`` (None: open)."""
    m = np.ones(len(t), bool)
    if start_s is not None:
        m &= t >= start_s
    if stop_s is not None:
        m &= t < stop_s
    return m


def damage_problems(path, index, start_s: float | None = None, stop_s: float | None = None) -> list[tuple[int, str]]:
    """``(frames lost, note)`` of an index's damaged places (``damage_*`` arrays, frame spans
    ``start``/``end``) with time in ``[start_s, stop_s)``: a place loses the frames its skipped
    bytes held (at least one). Shared by the Velodyne and the Ouster index."""
    frame_bytes = float(np.median(index.end - index.start)) if len(index.start) else 1.0
    out = []
    for i in np.flatnonzero(in_span(index.damage_t_s, start_s, stop_s)):
        skipped = int(index.damage_skipped[i])
        out.append((max(1, int(np.ceil(skipped / frame_bytes))),
                    f"{path}: record #{int(index.damage_record[i])} at byte {int(index.damage_offset[i])} is "
                    f"damaged ({index.damage_what[i]}); {skipped:,} bytes skipped to the next plausible record"))
    return out


def check_damage(path, index) -> None:
    """Raise :class:`PcapDamageError` for an index's first damaged place (if any)."""
    if len(index.damage_offset):
        raise PcapDamageError(f"{path}: record #{int(index.damage_record[0])} at byte {int(index.damage_offset[0])} "
                              f"is damaged ({index.damage_what[0]}); rainfall features --allow-partial reads on "
                              "past it")


def _identity(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def _index_path(path: Path) -> Path:
    from rainfall_core.cachefile import cache_root
    key = hashlib.sha256(json.dumps([INDEX_VERSION, *_identity(path)]).encode()).hexdigest()[:20]
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in path.name)
    return cache_root() / "pcap-index" / f"{safe}-{key}.npz"


_INDEXES: OrderedDict[tuple, PcapIndex] = OrderedDict()
_INDEX_LOCK = threading.Lock()


def pcap_index(path: str | os.PathLike[str], *, progress: bool = False) -> PcapIndex:
    """The index of a capture: from memory, else the disk cache, else one pass over the file."""
    from rainfall_core.cachefile import load_arrays, store_arrays
    p = Path(path)
    ident = _identity(p)
    with _INDEX_LOCK:
        hit = _INDEXES.get(ident)
        if hit is not None:
            _INDEXES.move_to_end(ident)
            return hit
    cache = _index_path(p)
    arrays = load_arrays(cache, PcapIndex.saved_names())
    index = PcapIndex.from_arrays(arrays) if arrays is not None else None
    if index is None:
        index = build_index(p, progress=progress)
        store_arrays(cache, index.arrays())
    with _INDEX_LOCK:
        _INDEXES[ident] = index
        while len(_INDEXES) > 16:
            _INDEXES.popitem(last=False)
    return index


class _IndexBuilder:
    """Builds a :class:`PcapIndex` block by block in bounded memory: the data packets of a block
    are checked against the stream with ``CONTEXT`` packets of the blocks before and after it
    (so a block is finished when the next one is read), then reduced to revolution starts,
    refused packets and loss counts."""

    CONTEXT = 64

    def __init__(self, record_bytes: int) -> None:
        self.record_bytes = record_bytes
        self.pending: dict[str, np.ndarray] | None = None
        self.tail: dict[str, np.ndarray] | None = None  # last accepted packets of the finished blocks
        self.pos_t: list[float] = []
        self.pos_at: list[int] = []
        self.n_data = 0
        self.starts: list[tuple[int, float]] = []  # (record offset, time) of each revolution's first packet
        self.ends: list[int] = []
        self.counts: list[int] = []
        self.last: tuple[int, int, float, int] | None = None  # accepted: (us, az1, t, record offset)
        self.refused: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.block_t: list[tuple[int, float]] = []
        self.last_rec_end = 0
        self.step: float | None = None
        self.lost = 0
        self.gaps = 0

    def position(self, t: float) -> None:
        self.pos_t.append(t)
        self.pos_at.append(self.n_data)

    def add(self, block: dict[str, np.ndarray]) -> None:
        block["first"] = np.array(self.n_data, np.int64)  # data packets before this block
        self.n_data += len(block["us"])
        if self.pending is not None:
            self._finish_block(self.pending, block)
        self.pending = block

    def _times(self, blk: dict[str, np.ndarray]) -> np.ndarray:
        """The packets' times: the sensor's timestamp on the hour of the last position packet
        before it (the rule of ``io.velodyne.PacketDecoder.packet_time``), the capture time
        before any."""
        t = blk["cap"].copy()
        if self.pos_t:
            n = len(blk["us"])
            ref_i = np.searchsorted(np.asarray(self.pos_at), int(blk["first"]) + np.arange(n), side="right") - 1
            has = ref_i >= 0
            ref = np.asarray(self.pos_t)[np.maximum(ref_i, 0)]
            ts = np.floor(ref / 3600.0) * 3600.0 + blk["us"].astype(np.float64) * 1e-6
            ts = np.where(ts < ref - 1800.0, ts + 3600.0, np.where(ts > ref + 1800.0, ts - 3600.0, ts))
            t = np.where(has, ts, t)
        return t

    def _finish_block(self, blk: dict[str, np.ndarray], nxt: dict[str, np.ndarray] | None) -> None:
        code = blk["code"].copy()
        ok = np.flatnonzero(code == 0)
        c = self.CONTEXT
        parts_us, parts_a0, parts_a1 = [], [], []
        n_prev = 0
        if self.tail is not None:
            n_prev = len(self.tail["us"])
            parts_us.append(self.tail["us"])
            parts_a0.append(self.tail["az0"])
            parts_a1.append(self.tail["az1"])
        parts_us.append(blk["us"][ok])
        parts_a0.append(blk["az0"][ok])
        parts_a1.append(blk["az1"][ok])
        if nxt is not None:
            nok = np.flatnonzero(nxt["code"] == 0)[:c]
            parts_us.append(nxt["us"][nok])
            parts_a0.append(nxt["az0"][nok])
            parts_a1.append(nxt["az1"][nok])
        sub = _stream_checks(np.concatenate(parts_us), np.concatenate(parts_a0), np.concatenate(parts_a1))
        code[ok] = sub[n_prev:n_prev + len(ok)]
        t = self._times(blk)
        if len(t):
            self.block_t.append((int(blk["rec"][0]), float(t[0])))
        bad = np.flatnonzero(code != 0)
        if len(bad):
            self.refused.append((blk["rec"][bad], code[bad], t[bad]))
        good = np.flatnonzero(code == 0)
        if len(good) == 0:
            return
        us, a0 = blk["us"][good].astype(np.int64), blk["az0"][good].astype(np.int64)
        a1, tg, rec = blk["az1"][good].astype(np.int64), t[good], blk["rec"][good]
        n = len(good)
        # Revolutions: a new one where the azimuth comes round (or after a pause).
        if self.last is not None:
            us = np.concatenate([[self.last[0]], us])
            prev_a1 = np.concatenate([[self.last[1]], a1[:-1]])
            prev_t = np.concatenate([[self.last[2]], tg[:-1]])
            is_cut = (a0 < prev_a1 - 18000) | (tg - prev_t > MAX_REVOLUTION_S)
        else:
            is_cut = np.zeros(n, bool)
            is_cut[0] = True
            is_cut[1:] = (a0[1:] < a1[:-1] - 18000) | (np.diff(tg) > MAX_REVOLUTION_S)
        cut = np.flatnonzero(is_cut)
        bounds = np.concatenate([cut, [n]])
        if self.counts:  # the revolution open from the block before goes on up to the first cut
            self.counts[-1] += int(bounds[0])
        for k, i in enumerate(cut):
            if self.starts:  # close the open revolution after its last packet
                self.ends.append(int(rec[i - 1]) + self.record_bytes if i > 0 else self.last_rec_end)
            self.starts.append((int(rec[i]), float(tg[i])))
            self.counts.append(int(bounds[k + 1] - i))
        self.last_rec_end = int(rec[-1]) + self.record_bytes
        # Loss among the packets taken, as StreamCheck counts it.
        dt = np.diff(us) % StreamCheck.HOUR_US
        pos_dt = dt[(dt > 0) & (dt < StreamCheck.HOUR_US // 2)]
        small = pos_dt[pos_dt < 2e4]
        if len(small) >= 10:
            self.step = float(np.median(small))
        if self.step:
            runs = pos_dt[(pos_dt > 1.5 * self.step) & (pos_dt <= StreamCheck.MAX_LOSS_GAP_S * 1e6)]
            self.lost += int(np.sum(np.round(runs / self.step) - 1))
            self.gaps += int(np.sum(pos_dt > StreamCheck.MAX_LOSS_GAP_S * 1e6))
        self.last = (int(blk["us"][good[-1]]), int(a1[-1]), float(tg[-1]), int(rec[-1]))
        self.tail = {k: blk[k][good[-c:]] for k in ("us", "az0", "az1")}

    def finish(self) -> None:
        if self.pending is not None:
            self._finish_block(self.pending, None)
            self.pending = None
        if self.starts:
            self.ends.append(self.last_rec_end)


def build_index(path: str | os.PathLike[str], *, progress: bool = False) -> PcapIndex:
    """One pass over a capture (see the module docstring): the revolutions, refused packets and
    damaged places. Memory: a few blocks of the file and a few numbers per revolution."""
    p = Path(path)
    b = CaptureBlocks(p)
    builder = _IndexBuilder(16 + b.h.l2 + 28 + PACKET_BYTES)  # the span ends after the last packet's record
    product: int | None = None
    other = n_pos = 0
    bar = None
    if progress:
        import sys

        from tqdm import tqdm
        bar = tqdm(total=b.size, desc=f"{p.name}: index", unit="B", unit_scale=True, file=sys.stderr, leave=False)
    try:
        for buf, base, runs in b.blocks():
            pos_in_block = False
            parts: dict[str, list[np.ndarray]] = {k: [] for k in ("us", "az0", "az1", "code", "rec", "cap")}
            for run in (run_fields(buf, *r, b.h) for r in runs):
                data = run.length == PACKET_BYTES
                if run.length[0] == POSITION_PACKET_BYTES or not data.any():
                    other += int((run.length != POSITION_PACKET_BYTES).sum())
                    posm = np.flatnonzero(run.length == POSITION_PACKET_BYTES)
                    n_pos += len(posm)
                    if len(posm) and not pos_in_block:  # the hour: one position packet per block is plenty
                        at = int(run.pay[posm[0]])
                        tp = position_time(buf[at:at + POSITION_PACKET_BYTES].tobytes())
                        if tp is not None:
                            if parts["us"]:  # the data packets read so far in this block come first
                                builder.add({k: np.concatenate(v) for k, v in parts.items()})
                                parts = {k: [] for k in parts}
                            builder.position(tp)
                            pos_in_block = True
                    continue
                other += int((~data).sum())
                pv = packet_view(buf, run)
                if not data.all():  # (indexing copies whole packets: only when a run is mixed)
                    pv = pv[data]
                if product is None:
                    known = [int(i) for i in pv["pid"][:100] if int(i) in PRODUCT_IDS]
                    product = known[0] if known else None
                    if product is None:
                        continue
                # copies: the buffer is reused for the next block
                parts["code"].append(_packet_checks(pv, PRODUCT_IDS[product]))
                parts["rec"].append(base + run.start + run.size * np.flatnonzero(data))
                parts["cap"].append(run.t[data])
                parts["us"].append(pv["stamp"].copy())
                parts["az0"].append(pv["blocks"]["azimuth"][:, 0].copy())
                parts["az1"].append(pv["blocks"]["azimuth"][:, 11].copy())
            if parts["us"]:
                builder.add({k: np.concatenate(v) for k, v in parts.items()})
            if bar is not None:
                bar.n = min(base + len(buf), b.size)
                bar.refresh()
        builder.finish()
    finally:
        b.close()
        if bar is not None:
            bar.close()
    if product is None:
        raise BagError(f"{p}: no VLS-128 or VLP-32C data packets (1206 bytes, product id 0xA1/0x28); an Ouster "
                       f"capture needs its metadata JSON beside it ({p.with_suffix('.json').name})")
    ref = builder.refused
    refused_off = np.concatenate([r[0] for r in ref]) if ref else np.zeros(0, np.int64)
    bt = np.array(builder.block_t) if builder.block_t else np.zeros((0, 2))

    def time_at(offset: int) -> float:
        if not len(bt):
            return 0.0
        return float(bt[max(int(np.searchsorted(bt[:, 0], offset, "right")) - 1, 0), 1])

    starts = np.array(builder.starts, dtype=np.float64).reshape(-1, 2)
    return PcapIndex(
        product_id=product, t_s=starts[:, 1].copy(), start=starts[:, 0].astype(np.int64),
        end=np.array(builder.ends, np.int64), packets=np.array(builder.counts, np.int64),
        refused=refused_off, refused_code=np.concatenate([r[1] for r in ref]) if ref else np.zeros(0, np.int8),
        refused_t_s=np.concatenate([r[2] for r in ref]) if ref else np.zeros(0),
        **damage_fields(b.damage, time_at),
        counts={"records": b.records, "data_packets": builder.n_data, "position_packets": n_pos,
                "other_packets": other, "refused": int(len(refused_off)), "truncated_end": b.truncated_end,
                "lost": builder.lost, "gaps": builder.gaps})


def _frame_offsets(f, index: PcapIndex, i: int, h: PcapHeader) -> tuple[np.ndarray, np.ndarray]:
    """``(buffer, payload offsets (P,))`` of the accepted data packets of revolution ``i`` (one read
    of its byte span)."""
    start, end = int(index.start[i]), int(index.end[i])
    buf = np.frombuffer(os.pread(f.fileno(), end - start, start), np.uint8)
    runs, _, _ = scan_records(buf, 0, h)
    lo, hi = np.searchsorted(index.refused, [start, end]) if len(index.refused) else (0, 0)
    refused = index.refused[lo:hi] - start
    out = []
    for run in (run_fields(buf, *r, h) for r in runs):
        data = run.length == PACKET_BYTES
        if hi > lo:
            data &= ~np.isin(run.start + run.size * np.arange(run.count), refused)
        out.append(run.pay[data])
    return buf, (np.concatenate(out) if out else np.zeros(0, np.int64))


def _frame_packets(f, index: PcapIndex, i: int, h: PcapHeader) -> list[bytes]:
    """The accepted data packets of revolution ``i`` as bytes."""
    buf, at = _frame_offsets(f, index, i, h)
    return [buf[a:a + PACKET_BYTES].tobytes() for a in at]


def _max_range(bounds) -> float:
    if bounds is None:
        return 250.0
    (x0, y0, z0), (x1, y1, z1) = bounds
    far = [max(abs(a), abs(b)) for a, b in ((x0, x1), (y0, y1), (z0, z1))]
    return float(np.sqrt(sum(v * v for v in far))) + 0.05


class _FrameDecoder:
    """Revolutions of an indexed capture: decoded in bulk (``io.packet_batch``) when the
    calibration allows, else by velodyne-decoder's ``ScanDecoder``; only points within the crop
    box's reach are made."""

    def __init__(self, path: Path, index: PcapIndex, *, bounds=None, calibration=None) -> None:
        from rainfall_core.io.packet_batch import beam_table
        self.path, self.index = path, index
        self.max_range_m = _max_range(bounds)
        self.table = beam_table(index.fmt, calibration)
        self.decoder = None
        if self.table is None:
            import velodyne_decoder as vd
            self.vd = vd
            cfg = vd.Config()
            cfg.model = index.fmt.decoder_model()
            if calibration is not None:
                cfg.calibration = calibration
            cfg.max_range = self.max_range_m
            cfg.min_range = 0.0
            cfg.timestamp_first_packet = True
            self.decoder = vd.ScanDecoder(cfg)
        self.f = open(path, "rb")
        self.h = read_header(path, self.f)

    def close(self) -> None:
        self.f.close()

    def __call__(self, i: int) -> np.ndarray:
        from rainfall_core.io.packet_batch import decode_revolution, packet_blocks
        from rainfall_core.io.velodyne import DECODED_DTYPE
        buf, at = _frame_offsets(self.f, self.index, i, self.h)
        if self.table is not None:
            blocks, mode = packet_blocks(buf, at)
            return decode_revolution(blocks, mode, self.index.fmt, self.table, self.max_range_m)
        t = float(self.index.t_s[i])
        assert self.decoder is not None  # made when there is no beam table
        vec = self.vd.PacketVector([self.vd.VelodynePacket(t, buf[a:a + PACKET_BYTES].tobytes()) for a in at])
        _stamp, cloud = self.decoder.decode(vec, False)
        cloud = np.asarray(cloud, dtype=np.float32).reshape(-1, 8)
        out = np.empty(len(cloud), dtype=DECODED_DTYPE)
        for k, name in ((0, "x"), (1, "y"), (2, "z"), (3, "intensity"), (6, "ring"), (7, "return_type")):
            out[name] = cloud[:, k]
        return out


def iter_pcap_revolutions(path: str | os.PathLike[str], fmt: PacketFormat | None = None, *, calibration=None,
                          stats: PcapStats | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """``(t_s, points)`` of every revolution of a pcap recording (``velodyne.DECODED_DTYPE``)."""
    p = Path(path)
    index = pcap_index(p)
    if stats is not None:
        c = index.counts
        stats.data_packets, stats.position_packets = c["data_packets"], c["position_packets"]
        stats.other_packets, stats.rejected = c["other_packets"], c["refused"]
        stats.truncated_end = bool(c["truncated_end"])
        stats.damage = [n for _, n in index.problems(p)]
    dec = _FrameDecoder(p, index, calibration=calibration)
    try:
        for i in range(len(index.t_s)):
            yield float(index.t_s[i]), dec(i)
    finally:
        dec.close()


# ---------------------------------------------------------------------------------------------
# A pcap file as a bag (io.bags dispatches here for .pcap paths)


def _frame(t_s: float, points: np.ndarray, index: int, bounds):
    n = len(points)
    if bounds is not None:
        (x0, y0, z0), (x1, y1, z1) = bounds
        m = ((points["x"] >= x0) & (points["x"] <= x1) & (points["y"] >= y0) & (points["y"] <= y1)
             & (points["z"] >= z0) & (points["z"] <= z1))
        points = points[m]
    return Frame(t_s=t_s, points=points, index=index, bag_time_ns=int(round(t_s * 1e9)), message_points=n)


def checked_index(path, *, loss: ReadLoss | None = None, start_s: float | None = None,
                  stop_s: float | None = None) -> PcapIndex:
    """The index of ``path``; damage raises :class:`PcapDamageError` unless ``loss`` is given, which
    then receives the damage and refused packets with time in ``[start_s, stop_s)``."""
    return checked(pcap_index(path), path, loss=loss, start_s=start_s, stop_s=stop_s)


def checked(index, path, *, loss: ReadLoss | None = None, start_s: float | None = None,
            stop_s: float | None = None):
    """``index`` (a :class:`CaptureIndex` of ``path``, any sensor's) once its damage is dealt with:
    :class:`PcapDamageError` for the first damaged place or refused packet, or, with ``loss``, each
    problem with time in ``[start_s, stop_s)`` recorded there."""
    if loss is None:
        index.check(path)
    else:
        for count, note in index.problems(path, start_s, stop_s):
            loss.add(count, note)
    return index


def indexed_frames(index, read, start_s: float | None = None, stop_s: float | None = None, *, bounds=None,
                   select: Callable[[float], bool] | None = None) -> Iterator[Frame]:
    """The ``Frame`` of every frame of an index (``t_s``) in ``[start_s, stop_s)``, read by ``read(i)``
    (not read when ``select(t)`` says no). Shared by the Velodyne and the Ouster captures."""
    lo = 0 if start_s is None else int(np.searchsorted(index.t_s, start_s, "left"))
    hi = len(index.t_s) if stop_s is None else int(np.searchsorted(index.t_s, stop_s, "left"))
    for i in range(lo, hi):
        t = float(index.t_s[i])
        if select is not None and not select(t):
            yield Frame(t_s=t, points=None, index=i, bag_time_ns=int(round(t * 1e9)))  # type: ignore[arg-type]
            continue
        yield _frame(t, read(i), i, bounds)


def indexed_frame_at(path, index, read, t_ns: int, bounds=None) -> Frame:
    """The frame of an index at ``t_ns`` (BagError naming the file if there is none)."""
    times = index.times_ns
    i = int(np.searchsorted(times, t_ns))
    if i >= len(times) or times[i] != t_ns:
        raise BagError(f"{path}: no frame at {t_ns} ns")
    return _frame(float(index.t_s[i]), read(i), i, bounds)


def iter_pcap_frames(path, start_s: float | None = None, stop_s: float | None = None, *, bounds=None,
                     select: Callable[[float], bool] | None = None, loss: ReadLoss | None = None):
    """``io.bags.Frame`` of every revolution with ``start_s <= t < stop_s`` (like ``iter_clouds``)."""
    p = Path(path)
    index = checked_index(p, loss=loss, start_s=start_s, stop_s=stop_s)
    dec = _FrameDecoder(p, index, bounds=bounds)
    try:
        yield from indexed_frames(index, dec, start_s, stop_s, bounds=bounds, select=select)
    finally:
        dec.close()


def pcap_frame_times_ns(path) -> np.ndarray:
    """(F,) int64 ns of every revolution the capture holds (from the index; damage does not raise
    here: reading the frames does, ``iter_pcap_frames``)."""
    return pcap_index(path).times_ns


def read_pcap_frame_at(path, t_ns: int, *, bounds=None):
    p = Path(path)
    index = checked_index(p)
    dec = _FrameDecoder(p, index, bounds=bounds)
    try:
        return indexed_frame_at(p, index, dec, t_ns, bounds)
    finally:
        dec.close()
