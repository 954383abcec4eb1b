"""Velodyne data packets in, whole revolutions out: what every live source decodes with.

``PacketDecoder`` checks each packet (``io.velodyne.check_packet``, ``StreamCheck``) and collects
the packets of a revolution; when the azimuth comes round it decodes them at once with numpy
(``io.packet_batch``: only the points within ``max_range_m``), so a packet costs a few
microseconds of Python (18,000 of them a second from a dual-return VLS-128). A calibration with
corrections the bulk decoder lacks is decoded packet by packet by ``velodyne-decoder``'s
``StreamDecoder`` instead (as is everything with ``bulk=False``: the reference the bulk
decoder is tested against).
"""

from __future__ import annotations

import math

import numpy as np

from rainfall_core.io.velodyne import (
    DECODED_DTYPE,
    MAX_REVOLUTION_S,
    PACKET_BYTES,
    PacketFormat,
    StreamCheck,
    check_packet,
    position_time,
)


class PacketDecoder:
    """Packets in, whole revolutions out (see the module docstring).

    ``feed(host_time_s, data)`` returns ``(stamp_s, points DECODED_DTYPE)`` when ``data`` closes
    a revolution, else None. Malformed packets (``check_packet``) and packets that do not follow
    the stream (``StreamCheck``: timestamp or azimuth jumps) are refused before the decoder and
    counted in ``rejected`` with the last reason in ``last_error``; ``stream`` holds the lost,
    reordered and gap counts. A revolution whose azimuth does not come round within
    ``MAX_REVOLUTION_S`` (a stuck azimuth) is dropped and counted too, so memory stays bounded.
    An exception anywhere in a packet's handling refuses that packet only. ``stamp_s`` is the
    revolution's first packet time: the sensor's own timestamp (us past the hour) on the hour of
    the last position packet when one was seen (``set_hour``), else the host's receive time.
    """

    def __init__(self, fmt: PacketFormat, *, calibration=None, max_range_m: float = 250.0,
                 bulk: bool = True) -> None:
        import velodyne_decoder as vd

        from rainfall_core.io.packet_batch import beam_table
        self.fmt = fmt
        #: Points farther than this are not made (the bulk path; the reader's crop box reach).
        self.max_range_m = float(max_range_m)
        self.table = beam_table(fmt, calibration) if bulk else None
        self._pending: list[bytes] = []
        self._last_az = 0
        cfg = vd.Config()
        cfg.model = fmt.decoder_model()
        if calibration is not None:
            cfg.calibration = calibration
        cfg.max_range = float(max_range_m)
        cfg.min_range = 0.0
        cfg.timestamp_first_packet = True
        self._vd = vd
        self._config = cfg
        self._decoder = vd.StreamDecoder(cfg)
        self.hour_start_s: float | None = None
        self.position_s: float | None = None
        self.rejected = 0
        self.accepted = 0
        self.last_error: str | None = None
        self.stream = StreamCheck()
        self._rev_start_s: float | None = None

    def set_position(self, packet: bytes) -> bool:
        """Take the time of a position packet (True if it had one)."""
        t = position_time(packet)
        if t is None:
            return False
        self.position_s = t
        self.hour_start_s = math.floor(t / 3600.0) * 3600.0
        return True

    def set_hour(self, hour_start_s: float) -> None:
        self.hour_start_s = hour_start_s
        self.position_s = hour_start_s

    def packet_time(self, host_time_s: float, data: bytes) -> float:
        """The packet's time: the sensor's timestamp on the hour of the last position packet,
        else ``host_time_s``."""
        if self.hour_start_s is None or self.position_s is None:
            return host_time_s
        us = int.from_bytes(data[1200:1204], "little")
        t = self.hour_start_s + us * 1e-6
        # The hour rolled over between the position packet and this one (or just before it).
        if t < self.position_s - 1800.0:
            t += 3600.0
        elif t > self.position_s + 1800.0:
            t -= 3600.0
        return t

    def _refuse(self, reason: str) -> None:
        self.rejected += 1
        self.last_error = reason

    def feed(self, host_time_s: float, data: bytes):
        try:
            return self._feed(host_time_s, data)
        except Exception as exc:  # noqa: BLE001 - one packet's failure refuses that packet, never the stream
            self._refuse(f"packet handling failed: {type(exc).__name__}: {exc}")
            self._decoder = self._vd.StreamDecoder(self._config)
            self._rev_start_s = None
            return None

    def _feed(self, host_time_s: float, data: bytes):
        reason = check_packet(data, self.fmt)
        if reason is None:
            reason = self.stream.check(data)
            if reason == "reordered (late) packet":
                return None
        if reason is not None:
            self._refuse(reason)
            return None
        self.accepted += 1
        t = self.packet_time(host_time_s, data)
        if self.table is not None:
            return self._collect(t, data)
        if self._rev_start_s is None:
            self._rev_start_s = t
        elif t - self._rev_start_s > MAX_REVOLUTION_S:
            self._refuse(f"the azimuth did not come round in {MAX_REVOLUTION_S:g} s: revolution dropped")
            self._decoder = self._vd.StreamDecoder(self._config)
            self._rev_start_s = t
        try:
            result = self._decoder.decode(t, data, False)
        except Exception as exc:  # noqa: BLE001 - the C++ decoder raises RuntimeError subclasses
            self._refuse(f"decoder: {exc}")
            self._decoder = self._vd.StreamDecoder(self._config)
            self._rev_start_s = None
            return None
        if result is None:
            return None
        self._rev_start_s = t  # this packet opens the next revolution
        return self._convert(result)

    def _collect(self, t: float, data: bytes):
        """Bulk path: keep the packet; a revolution is complete when the azimuth comes round."""
        az0 = data[2] | data[3] << 8
        out = None
        if self._pending and az0 < self._last_az - 18000:
            out = self._flush()
        if not self._pending:
            self._rev_start_s = t
        elif self._rev_start_s is not None and t - self._rev_start_s > MAX_REVOLUTION_S:
            self._refuse(f"the azimuth did not come round in {MAX_REVOLUTION_S:g} s: revolution dropped")
            self._pending.clear()
            self._rev_start_s = t
        self._pending.append(data)
        self._last_az = data[1102] | data[1103] << 8
        return out

    def _flush(self):
        from rainfall_core.io.packet_batch import decode_revolution, packet_blocks
        assert self.table is not None and self._rev_start_s is not None
        buf = np.frombuffer(b"".join(self._pending), np.uint8)
        blocks, mode = packet_blocks(buf, np.arange(len(self._pending), dtype=np.int64) * PACKET_BYTES)
        self._pending = []
        return self._rev_start_s, decode_revolution(blocks, mode, self.fmt, self.table, self.max_range_m)

    def finish(self):
        """The last, partial revolution (None if there is none)."""
        if self.table is not None:
            return self._flush() if self._pending else None
        result = self._decoder.finish(False)
        return None if result is None else self._convert(result)

    def _convert(self, result):
        # The decoder's contiguous float32 layout (x y z intensity time column ring return_type,
        # ``velodyne_decoder.PointField``) is 3-4x faster to produce than its structs.
        stamp, cloud = result
        t = _host_stamp(stamp)
        cloud = np.asarray(cloud, dtype=np.float32).reshape(-1, 8)
        out = np.empty(len(cloud), dtype=DECODED_DTYPE)
        for i, name in ((0, "x"), (1, "y"), (2, "z"), (3, "intensity"), (6, "ring"), (7, "return_type")):
            out[name] = cloud[:, i]
        return t, out


def _host_stamp(stamp) -> float:
    """Seconds of a velodyne-decoder ``TimePair`` (or a float): the time we fed it."""
    for attr in ("host",):
        v = getattr(stamp, attr, None)
        if v is not None:
            return float(v)
    return float(stamp)


def decode_packets(packets, fmt: PacketFormat, times_s=None, *, calibration=None,
                   bulk: bool = True) -> list[tuple[float, np.ndarray]]:
    """Decode a sequence of packets (bytes or PACKET_DTYPE records) into revolutions."""
    return feed_all(PacketDecoder(fmt, calibration=calibration, bulk=bulk), packets, times_s)


def feed_all(dec, packets, times_s=None) -> list[tuple[float, np.ndarray]]:
    """Feed every packet (bytes, uint8 rows or numpy records) to a decoder with ``feed(t_s, data)``
    and ``finish()`` (``PacketDecoder``, ``io.ouster_decoder.OusterDecoder``); the frames it closed,
    the last one included. ``times_s`` (P,) host arrival times, default 0."""
    out = []
    for i, p in enumerate(packets):
        data = p.tobytes() if isinstance(p, np.void) else bytes(p)
        r = dec.feed(float(times_s[i]) if times_s is not None else 0.0, data)
        if r is not None:
            out.append(r)
    r = dec.finish()
    if r is not None:
        out.append(r)
    return out
