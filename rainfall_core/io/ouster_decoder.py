"""Ouster lidar packets in, whole frames out: the live sources' and the capture reader's decoder.

Frames are split by the packets' **frame id** (the sensor counts its frames, 16 bits), not by the
azimuth coming round: a frame is complete when the packet holding the last column of the azimuth
window arrives (no wait for the next frame's first packet) or, if that one is lost, when the frame
id moves on. ``OusterStream`` keeps the rules a packet must follow in its stream (the checks of
``io.ouster.check_packet`` come first):

* the frame id is the current one or the next (mod 2^16); any other id is a jump, taken only when
  ``RESYNC_PACKETS`` packets in a row agree on the new count (a sensor restart), else refused;
* within a frame the measurement ids move forward: a packet whose columns are at or behind the
  last one taken is late (counted as reordered, not decoded), a gap counts its packets as lost
  (so do the columns missing at the end of a frame and at the start of the next one);
* a frame never holds more packets than the frame has (a stuck frame id cannot grow memory).

The frame's time is its first valid column's timestamp: unix time when the sensor is synchronised
(PTP or GPS: timestamps past 2001), else the host (capture) time of the stream's first packet
plus the sensor clock's time since then.
"""

from __future__ import annotations

import numpy as np

from rainfall_core.io.ouster import (
    UNIX_TIME_MIN_NS,
    OusterMetadata,
    check_packet,
    column_valid,
    decode_packets,
    packet_dtype,
    xyz_lut,
)
from rainfall_core.io.packet_decoder import feed_all

RESYNC_PACKETS = 8


class OusterStream:
    """The stream rules of the module docstring for one sensor's packets (no decoding).

    ``add(data) -> (verdict, closed)``: verdict None (taken), "reordered ..." (late: counted, not
    used) or why the packet is refused; ``closed`` the packets of a frame that is complete now (a
    list of bytes; its first valid column's timestamp in ``frame_ts``) or None. Counters: ``lost``
    packets, ``reordered``, ``refused``, ``gaps`` (frame id jumps taken), ``resyncs``.
    """

    def __init__(self, meta: OusterMetadata) -> None:
        self.meta = meta
        self.dtype = packet_dtype(meta)
        self.frame: int | None = None      # the open frame's id
        self.done: int | None = None       # the id of the last frame closed
        self.last_mid = -1
        self.pending: list[bytes] = []
        self.tags: list = []                # what the caller gave with each pending packet
        self.closed_tags: list = []         # ... with the packets of the frame closed last
        self.pending_ts: int | None = None  # first valid column timestamp of the open frame (ns)
        self.frame_ts: int | None = None    # ... of the frame closed last
        self.lost = self.reordered = self.refused = self.gaps = self.resyncs = 0
        self._chain: tuple[int, int] = (-1, 0)  # (frame id, packets agreeing) of a jump
        cpp, w = meta.columns_per_packet, meta.columns_per_frame
        lo, hi = meta.column_window
        if lo > hi:  # a window across column 0: a frame runs from column 0 to the end
            lo, hi = 0, w - 1
        self._first_mid, self._last_mid = (lo // cpp) * cpp, (hi // cpp) * cpp

    def _parse(self, data: bytes) -> tuple[int, int, int | None]:
        pk = np.frombuffer(data, dtype=self.dtype, count=1)[0]
        cols = pk["columns"]
        fid = int(cols["frame_id"][0]) if self.meta.profile.legacy else int(pk["frame_id"])
        valid = column_valid(cols, self.meta)
        ts = int(cols["timestamp"][valid][0]) if valid.any() else None
        return fid, int(cols["measurement_id"][0]), ts

    def _packets(self, mid_from: int, mid_to: int) -> int:
        """Packets whose first columns lie strictly between two packets' first columns."""
        return max(0, (mid_to - mid_from) // self.meta.columns_per_packet - 1)

    def add(self, data: bytes, tag=None) -> tuple[str | None, list[bytes] | None]:
        fid, mid, ts = self._parse(data)
        cpp = self.meta.columns_per_packet
        closed = None
        ref = self.frame if self.frame is not None else self.done
        if ref is None or fid == self.frame:  # the first packet, or the open frame goes on
            if self.frame is not None:
                if mid <= self.last_mid:
                    self.reordered += 1
                    return "reordered (late or repeated) packet", None
                self.lost += self._packets(self.last_mid, mid)
        elif fid == self.done and self.frame is None:
            self.reordered += 1  # a late packet of the frame closed last
            return "reordered (late or repeated) packet", None
        elif fid == (ref + 1) & 0xFFFF:  # the next frame
            if self.frame is not None:  # its end was lost: close it now
                self.lost += self._packets(self.last_mid, self._last_mid + cpp)
                closed = self._close()
            self.lost += self._packets(self._first_mid - cpp, mid)
        else:  # a jump: taken when the new count holds for RESYNC_PACKETS packets
            f, n = self._chain
            n = n + 1 if fid in (f, (f + 1) & 0xFFFF) else 1
            self._chain = (fid, n)
            if n < RESYNC_PACKETS:
                self.refused += 1
                return f"frame id {fid} does not follow the stream's {ref}", None
            self.resyncs += 1
            self.gaps += 1
            closed = self._close() if self.frame is not None else None
        self._chain = (-1, 0)
        if self.frame == fid and len(self.pending) >= self.meta.packets_per_frame:
            self.refused += 1
            return f"frame {fid} already holds {len(self.pending)} packets", None
        self.frame, self.last_mid = fid, mid
        self.pending.append(data)
        self.tags.append(tag)
        if self.pending_ts is None and ts is not None:
            self.pending_ts = ts
        if mid >= self._last_mid and closed is None:  # the window's last column: the frame is complete
            closed = self._close()
        return None, closed

    def _close(self) -> list[bytes] | None:
        out, self.pending = self.pending, []
        self.closed_tags, self.tags = self.tags, []
        self.frame_ts, self.pending_ts = self.pending_ts, None
        self.done, self.frame = self.frame, None
        return out or None

    def finish(self) -> list[bytes] | None:
        """The open frame's packets (a capture that ends mid-frame)."""
        return self._close() if self.frame is not None else None


class FrameClock:
    """A frame's time from its first valid column's timestamp (module docstring): unix time as is,
    a sensor-start count anchored on the host time of the stream's first frame."""

    def __init__(self) -> None:
        self.anchor: tuple[float, int] | None = None  # (host s, sensor ns)

    def time(self, ts_ns: int | None, host_time_s: float) -> float:
        if ts_ns is None:
            return host_time_s
        if ts_ns >= UNIX_TIME_MIN_NS:
            return ts_ns * 1e-9
        if self.anchor is None or ts_ns < self.anchor[1]:  # the first frame, or the sensor restarted
            self.anchor = (host_time_s, ts_ns)
        return self.anchor[0] + (ts_ns - self.anchor[1]) * 1e-9


class OusterDecoder:
    """Packets in, frames out, with the interface of ``io.packet_decoder.PacketDecoder``:
    ``feed(host_time_s, data) -> (t_s, points DECODED_DTYPE) | None`` (never raises: any failure
    refuses the packet), ``finish()``, ``max_range_m``, counters ``rejected``, ``accepted``,
    ``last_error``, ``stream`` (lost, reordered, gaps), ``fmt`` (the metadata) and ``mismatch``:
    the first refusal when no packet was ever taken (the metadata does not fit the sensor)."""

    def __init__(self, meta: OusterMetadata, *, max_range_m: float = 250.0) -> None:
        self.fmt = meta
        self.max_range_m = float(max_range_m)
        self.lut = xyz_lut(meta)
        self.stream = OusterStream(meta)
        self.rejected = 0
        self.accepted = 0
        self.last_error: str | None = None
        self.mismatch: str | None = None
        self.clock = FrameClock()

    def set_position(self, packet: bytes) -> bool:  # Velodyne's position packets: none here
        return False

    def _refuse(self, reason: str) -> None:
        self.rejected += 1
        self.last_error = reason
        if self.accepted == 0 and self.mismatch is None:
            self.mismatch = reason

    def feed(self, host_time_s: float, data: bytes):
        try:
            reason = check_packet(data, self.fmt)
            if reason is not None:
                self._refuse(reason)
                return None
            reason, closed = self.stream.add(data, tag=host_time_s)
            if reason is not None:
                if not reason.startswith("reordered"):
                    self._refuse(reason)
                return None
            self.accepted += 1
            if closed is None:
                return None
            return self._decode(closed, self.stream.frame_ts, self.stream.closed_tags[0])
        except Exception as exc:  # noqa: BLE001 - one packet's failure refuses that packet, never the stream
            self._refuse(f"packet handling failed: {type(exc).__name__}: {exc}")
            return None

    def _decode(self, packets: list[bytes], ts_ns: int | None, host_time_s: float):
        pk = np.frombuffer(b"".join(packets), dtype=packet_dtype(self.fmt))
        return self.clock.time(ts_ns, host_time_s), decode_packets(pk, self.fmt, self.lut, max_range_m=self.max_range_m)

    def finish(self):
        closed = self.stream.finish()
        if closed is None:
            return None
        return self._decode(closed, self.stream.frame_ts, self.stream.closed_tags[0])


def decode_stream(packets, meta: OusterMetadata, times_s=None, *, max_range_m: float = 250.0
                  ) -> list[tuple[float, np.ndarray]]:
    """Decode a sequence of packets (bytes or (P, bytes) uint8 rows) into frames."""
    return feed_all(OusterDecoder(meta, max_range_m=max_range_m), packets, times_s)
