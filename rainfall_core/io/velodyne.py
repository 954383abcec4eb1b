"""Velodyne VLS-128 / VLP-32C packets: the formats, the encoder the simulator streams with, and
the packet checks every reader applies (``io.packet_decoder`` decodes them).

Data packet (1206 bytes, UDP port 2368), per the sensors' user manuals::

    12 firing blocks x 100 bytes:  uint16 block id (0xFFEE, 0xFFDD, 0xFFCC, 0xFFBB: lasers 0-31,
                                   32-63, 64-95, 96-127; little-endian on the wire, so the bytes
                                   read FF EE ...), uint16 azimuth (0.01 deg, 0..35999),
                                   32 x (uint16 distance in 4 mm units, uint8 reflectivity)
    uint32 timestamp               microseconds past the top of the hour of the first firing
    uint8  return mode             0x37 strongest, 0x38 last, 0x39 dual
    uint8  product id ("factory")  0xA1 VLS-128, 0x28 VLP-32C

Columns (one firing of every laser at one azimuth) per packet:

* VLS-128 single return: 3 columns x 4 banks = 12 blocks; dual return: 1 column, blocks 2k / 2k+1
  = bank k's last / strongest return, blocks 8-11 empty (no returns; they repeat the column's
  azimuth and bank ids, since decoders find revolutions by the last block's azimuth).
* VLP-32C single return: 12 columns, one block each; dual return: 6 columns, blocks 2k / 2k+1 =
  last / strongest return of column k.

In dual mode a beam holding one echo reports it in both blocks, and when the strongest echo is
also the last the strongest block holds the second strongest (``simulation.returns``).

Azimuth increases clockwise seen from above (the head spins clockwise); the ROS frame's angle is
``rot_correction - azimuth``. The simulator's column ``k`` (counter-clockwise, ``2 pi k / steps``)
therefore goes out at azimuth slot ``s = -k mod steps``, in increasing azimuth.

Lasers of one column do not fire at once: the VLS-128 fires 8 lasers per 2.665 us group (laser
``l`` in group ``l // 8 + 2 (l // 64)``, 20 groups a sequence), the VLP-32C two lasers per
2.304 us. The decoder turns each laser's delay into extra azimuth (``firing_delay_s``); the
simulator's column fires every laser at the column's azimuth, so decoded points of a simulated
frame are rotated by ``omega * delay`` (<= 0.12 deg) against it.

Position packets (512 bytes, UDP port 8308): uint32 microseconds past the hour at byte 198, PPS
status at 202, the NMEA ``$GPRMC`` sentence from byte 206. They give the hour the data packets'
timestamps count from.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import ConfigError

PACKET_BYTES = 1206
POSITION_PACKET_BYTES = 512
DATA_PORT = 2368
POSITION_PORT = 8308
BLOCKS = 12
LASERS_PER_BLOCK = 32
AZIMUTH_UNITS_PER_DEG = 100  # 0.01 deg
BANK_IDS = (0xEEFF, 0xDDFF, 0xCCFF, 0xBBFF)
RETURN_MODE_BYTES = {"strongest": 0x37, "last": 0x38, "dual": 0x39}
PPS_LOCKED = 2
#: ``return_type`` of the decoded points (velodyne-decoder 3): 0 unknown, then these bits.
DECODED_RETURN_STRONGEST = 1
DECODED_RETURN_LAST = 2

_BLOCK = np.dtype([("bank", "<u2"), ("azimuth", "<u2"),
                   ("measurements", [("distance", "<u2"), ("reflectivity", "u1")], (LASERS_PER_BLOCK,))])
PACKET_DTYPE = np.dtype([("blocks", _BLOCK, (BLOCKS,)), ("stamp_us", "<u4"), ("return_mode", "u1"),
                         ("product_id", "u1")])
assert PACKET_DTYPE.itemsize == PACKET_BYTES


@dataclass(frozen=True)
class PacketFormat:
    """Packet layout and timing of one sensor model.

    Attributes:
        model: the name users write (``VLS-128`` / ``VLP-32C``).
        sensor: the simulator's sensor preset (``simulation.load_sensor``).
        product_id: byte 1205 of every data packet.
        n_lasers: lasers (channels).
        distance_unit_m: range quantum of the distance field.
        group_s, lasers_per_group: firing group duration and size (timing per the manual).
        column_s: the firing sequence of one column, recharge included (VLS-128 53.3 us,
            VLP-32C 55.296 us): the time over which the head turns one column's azimuth step.
    """

    model: str
    sensor: str
    product_id: int
    n_lasers: int
    distance_unit_m: float
    group_s: float
    lasers_per_group: int
    column_s: float

    def columns_per_packet(self, return_mode: str) -> int:
        """Columns (azimuth firings of every laser) in one data packet."""
        dual = return_mode == "dual"
        if self.n_lasers == 128:
            return 1 if dual else 3
        return 6 if dual else 12

    def firing_delay_s(self) -> np.ndarray:
        """(L,) seconds from a column's first firing to each laser's firing."""
        lasers = np.arange(self.n_lasers)
        group = lasers // self.lasers_per_group
        if self.n_lasers == 128:
            group = group + 2 * (lasers // 64)  # two recharge slots after lasers 0-63
        return group * self.group_s

    def decoder_model(self):
        """The ``velodyne_decoder.Model`` of this sensor."""
        import velodyne_decoder as vd
        return vd.Model.VLS128 if self.n_lasers == 128 else vd.Model.VLP32C


FORMATS = {
    "VLS-128": PacketFormat("VLS-128", "vls128", 0xA1, 128, 0.004, 2.665e-6, 8, 53.3e-6),
    "VLP-32C": PacketFormat("VLP-32C", "vlp32c", 0x28, 32, 0.004, 2.304e-6, 2, 55.296e-6),
}
PRODUCT_IDS = {f.product_id: f for f in FORMATS.values()}


def packet_format(name: str, *, where: str = "model") -> PacketFormat:
    """The format named ``name`` (``VLS-128``, ``vls128``, ``VLP-32C``, ``vlp32c``, any case).

    Raises :class:`ConfigError` naming ``where`` and the known models otherwise.
    """
    key = name.strip().upper().replace("_", "-")
    for fmt in FORMATS.values():
        if key in (fmt.model, fmt.sensor.upper(), fmt.model.replace("-", "")):
            return fmt
    raise ConfigError(f"{where}: unknown sensor model '{name}' (known: {', '.join(FORMATS)})")


def format_for_sensor(sensor) -> PacketFormat:
    """The packet format of a simulator ``SensorModel`` (by its preset name)."""
    return packet_format(sensor.name, where="sensor")


# ---------------------------------------------------------------------------------------------
# Encoding (the simulator as a sensor)


@dataclass
class ColumnGrid:
    """A frame on the sensor's firing grid, in azimuth-slot order.

    ``distance`` / ``reflectivity``: (steps, L, R) uint16 / uint8, R = 1 (single return) or 2
    (dual: index 0 last, 1 strongest); distance 0 = no return. ``unplaced``: points that did not
    fall on a beam of the grid (should be 0 for simulator frames).
    """

    distance: np.ndarray
    reflectivity: np.ndarray
    unplaced: int


def frame_to_grid(points: np.ndarray, sensor, fmt: PacketFormat, return_mode: str) -> ColumnGrid:
    """Place a sensor-frame cloud (fields x y z intensity ring return_type) on the firing grid.

    Each point's laser comes from its ring (rank of the laser's elevation), its column from its
    angle minus the laser's azimuth offset; the distance field is the range in ``distance_unit_m``.
    A simulated frame knows each point's beam: :func:`beams_to_grid` skips this inversion.
    """
    steps, n_l = sensor.azimuth_steps, sensor.n_lasers
    if len(points) == 0:
        return beams_to_grid(np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, np.uint8), sensor, fmt,
                             return_mode)
    laser_of_ring = np.argsort(sensor.elevation_rad, kind="stable")
    ring = points["ring"].astype(np.int64)
    ok = ring < n_l
    laser = laser_of_ring[np.minimum(ring, n_l - 1)]
    x = points["x"].astype(np.float64)
    y = points["y"].astype(np.float64)
    z = points["z"].astype(np.float64)
    angle = np.arctan2(y, x) - sensor.azimuth_offset_rad[laser]
    column = np.rint(angle * steps / (2 * np.pi)).astype(np.int64) % steps
    names = points.dtype.names or ()
    rtype = points["return_type"] if "return_type" in names else np.full(len(points), 3, np.uint8)
    grid = beams_to_grid((column * n_l + laser)[ok], np.sqrt(x * x + y * y + z * z)[ok], points["intensity"][ok],
                         rtype[ok], sensor, fmt, return_mode)
    grid.unplaced += int((~ok).sum())
    return grid


def beams_to_grid(beam: np.ndarray, range_m: np.ndarray, intensity: np.ndarray, return_type: np.ndarray, sensor,
                  fmt: PacketFormat, return_mode: str) -> ColumnGrid:
    """Place echoes given by beam (firing-major index ``column * L + laser``, (N,)), range (m),
    reflectivity byte and ``return_type`` on the firing grid (the simulator's direct path)."""
    steps, n_l = sensor.azimuth_steps, sensor.n_lasers
    n_ret = 2 if return_mode == "dual" else 1
    dist = np.zeros((steps, n_l, n_ret), dtype=np.uint16)
    refl = np.zeros((steps, n_l, n_ret), dtype=np.uint8)
    if len(beam) == 0:
        return ColumnGrid(dist, refl, 0)
    beam = np.asarray(beam, dtype=np.int64)
    laser = beam % n_l
    slot = (-(beam // n_l)) % steps
    units = np.rint(np.asarray(range_m, dtype=np.float64) / fmt.distance_unit_m)
    ok = (units > 0) & (units <= 65535) & (beam >= 0) & (beam < steps * n_l)
    units = units.astype(np.uint16)
    # The simulator already reports the integer byte (quantized at its source); rint guards other clouds.
    inten = np.clip(np.rint(np.asarray(intensity, dtype=np.float64)), 0, 255).astype(np.uint8)
    rtype = np.asarray(return_type)
    cell = (slot * n_l + laser)[ok] * n_ret  # flat index of return 0 of each echo's firing
    units, inten, rtype = units[ok], inten[ok], rtype[ok]
    d_flat, r_flat = dist.reshape(-1), refl.reshape(-1)
    if n_ret == 1:
        d_flat[cell] = units
        r_flat[cell] = inten
    else:
        # 1 strongest -> strongest block, 2 last -> last block, 3 both -> both, 4 second strongest
        # -> the strongest block (its strongest echo is the last one).
        last = (rtype == 2) | (rtype == 3)
        strong = (rtype == 1) | (rtype == 3) | (rtype == 4)
        d_flat[cell[last]] = units[last]
        r_flat[cell[last]] = inten[last]
        d_flat[cell[strong] + 1] = units[strong]
        r_flat[cell[strong] + 1] = inten[strong]
    return ColumnGrid(dist, refl, int((~ok).sum()))


def encode_grid(grid: ColumnGrid, fmt: PacketFormat, return_mode: str, *, frame_start_s: float,
                frame_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Data packets of one revolution.

    Returns ``(packets (P,) PACKET_DTYPE, send_times_s (P,))``: packet ``p``'s first column fires
    at ``send_times_s[p]`` (unix s); its timestamp field is that time in us past the hour.
    """
    steps, n_l, n_ret = grid.distance.shape
    cpp = fmt.columns_per_packet(return_mode)
    if steps % cpp:
        raise ConfigError(f"sensor azimuth_steps = {steps} is not a multiple of the {cpp} columns of a "
                          f"{fmt.model} {return_mode}-return packet")
    n_p = steps // cpp
    pk = np.zeros(n_p, dtype=PACKET_DTYPE)
    az_slot = np.rint(np.arange(steps) * 36000.0 / steps).astype(np.int64) % 36000
    d, r = grid.distance, grid.reflectivity
    blocks = pk["blocks"]
    if fmt.n_lasers == 128:
        if n_ret == 1:
            # (P, 3 columns, 4 banks, 32) -> 12 blocks
            blocks["measurements"]["distance"][:] = d[:, :, 0].reshape(n_p, 3 * 4, 32)
            blocks["measurements"]["reflectivity"][:] = r[:, :, 0].reshape(n_p, 3 * 4, 32)
            blocks["bank"][:] = np.tile(np.array(BANK_IDS, dtype=np.uint16), 3)
            blocks["azimuth"][:] = np.repeat(az_slot.reshape(n_p, 3), 4, axis=1)
        else:
            # (P, 4 banks, 32, 2 returns) -> (P, 4, 2, 32) -> blocks 0..7
            def banks(a: np.ndarray) -> np.ndarray:
                return a.reshape(n_p, 4, 32, 2).transpose(0, 1, 3, 2).reshape(n_p, 8, 32)

            blocks["measurements"]["distance"][:, :8] = banks(d)
            blocks["measurements"]["reflectivity"][:, :8] = banks(r)
            blocks["bank"][:, :8] = np.repeat(np.array(BANK_IDS, dtype=np.uint16), 2)
            blocks["bank"][:, 8:] = np.array(BANK_IDS, dtype=np.uint16)
            blocks["azimuth"][:] = az_slot[:, None]
    else:
        if n_ret == 1:
            blocks["measurements"]["distance"][:] = d[:, :, 0].reshape(n_p, 12, 32)
            blocks["measurements"]["reflectivity"][:] = r[:, :, 0].reshape(n_p, 12, 32)
            blocks["azimuth"][:] = az_slot.reshape(n_p, 12)
        else:
            def pairs(a: np.ndarray) -> np.ndarray:
                return a.reshape(n_p, 6, 32, 2).transpose(0, 1, 3, 2).reshape(n_p, 12, 32)

            blocks["measurements"]["distance"][:] = pairs(d)
            blocks["measurements"]["reflectivity"][:] = pairs(r)
            blocks["azimuth"][:] = np.repeat(az_slot.reshape(n_p, 6), 2, axis=1)
        blocks["bank"][:] = BANK_IDS[0]
    t = frame_start_s + np.arange(n_p) * cpp / (steps * frame_rate_hz)
    pk["stamp_us"] = np.floor(np.mod(t, 3600.0) * 1e6).astype(np.uint32)
    pk["return_mode"] = RETURN_MODE_BYTES[return_mode]
    pk["product_id"] = fmt.product_id
    return pk, t


def position_packet(t_s: float) -> bytes:
    """A 512-byte position packet for unix time ``t_s`` (PPS locked, ``$GPRMC`` with date)."""
    buf = bytearray(POSITION_PACKET_BYTES)
    us = int(math.floor(math.fmod(t_s, 3600.0) * 1e6))
    buf[0xC6:0xCA] = us.to_bytes(4, "little")
    buf[0xCA] = PPS_LOCKED
    tm = time.gmtime(t_s)
    frac = t_s - math.floor(t_s)
    body = (f"GPRMC,{tm.tm_hour:02d}{tm.tm_min:02d}{tm.tm_sec + frac:06.3f},A,5824.0000,N,02643.0000,E,"
            f"000.0,000.0,{tm.tm_mday:02d}{tm.tm_mon:02d}{tm.tm_year % 100:02d},,,A")
    check = 0
    for ch in body.encode("ascii"):
        check ^= ch
    sentence = f"${body}*{check:02X}\r\n".encode("ascii")
    buf[0xCE:0xCE + len(sentence)] = sentence
    return bytes(buf)


def position_time(packet: bytes) -> float | None:
    """Unix time a position packet's NMEA ``$GPRMC`` sentence gives (None if absent or invalid)."""
    import calendar

    import velodyne_decoder as vd
    if len(packet) != POSITION_PACKET_BYTES:
        return None
    info = vd.TelemetryPacket(packet).parse_nmea()
    if info is None or info.utc_year <= 0:
        return None
    try:
        t = calendar.timegm((int(info.utc_year), int(info.utc_month), int(info.utc_day), int(info.utc_hours),
                             int(info.utc_minutes), 0))
    except (ValueError, OverflowError):  # a malformed sentence is "no time", not a crash
        return None
    return float(t) + float(info.utc_seconds)


def hour_start_from_position(packet: bytes) -> float | None:
    """Unix time of the top of the hour a position packet names (None if absent or invalid)."""
    t = position_time(packet)
    return None if t is None else math.floor(t / 3600.0) * 3600.0


# ---------------------------------------------------------------------------------------------
# Decoding (velodyne-decoder)


def sensor_calibration(sensor):
    """A ``velodyne_decoder.Calibration`` of the simulator's sensor: its per-laser elevation and
    azimuth offset, beams from one origin.

    The decoder's built-in factory tables also hold each laser's vertical optical offset (up to
    2 cm): decoded with those, a simulated point moves by that offset, well inside a rain drop's
    footprint. A stream from ``rainfall simulate`` decodes exactly with this calibration
    (``velodyne://...&calibration=simulator``).
    """
    import velodyne_decoder as vd
    lines = [f"num_lasers: {sensor.n_lasers}", f"distance_resolution: {format_for_sensor(sensor).distance_unit_m}",
             "lasers:"]
    for i, (rot, vert) in enumerate(zip(sensor.azimuth_offset_rad, sensor.elevation_rad)):
        lines += [f"  - laser_id: {i}", f"    rot_correction: {float(rot)!r}", f"    vert_correction: {float(vert)!r}"]
    return vd.Calibration.from_string("\n".join(lines) + "\n")

#: Fields of the decoded clouds (the pipeline's point layout: ``io.pointcloud2``).
DECODED_DTYPE = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32), ("intensity", np.float32),
                          ("ring", np.uint16), ("return_type", np.uint8)])


_MODE_BYTES = frozenset(RETURN_MODE_BYTES.values())
#: Longest a revolution may take (the slowest spin, 300 rpm, turns in 0.2 s).
MAX_REVOLUTION_S = 0.25
#: Largest azimuth step (0.01 deg) between two blocks of one packet: consecutive columns fire
#: ~55 us apart, 0.4 deg at the fastest spin (1200 rpm); 1 deg leaves room for any real sensor.
MAX_BLOCK_STEP = 100


#: The second byte of the 12 block ids (the first is 0xFF) in each layout a model sends: VLS-128
#: single return (banks in turn) and dual return (pairs, then the repeated column), VLP-32C.
_BANK_PATTERNS = {
    128: frozenset({bytes([0xEE, 0xDD, 0xCC, 0xBB] * 3), bytes([0xEE, 0xEE, 0xDD, 0xDD, 0xCC, 0xCC, 0xBB, 0xBB,
                                                           0xEE, 0xDD, 0xCC, 0xBB])}),
    32: frozenset({bytes([0xEE] * 12)}),
}
_AZIMUTHS = struct.Struct("<" + "2xH96x" * (BLOCKS - 1) + "2xH")


def check_packet(data: bytes, fmt: PacketFormat) -> str | None:
    """Why ``data`` is not a data packet of ``fmt`` (None when it is one).

    Checked before the decoder sees it: size, product id, return mode byte, the timestamp (us
    past the hour), every block id (a Velodyne bank id in the model's layout), every azimuth
    (0..35999) and the azimuth steps between the blocks (non-decreasing, at most
    ``MAX_BLOCK_STEP``, across 0 included). The common case costs a few byte comparisons and one
    unpack (18,000 packets a second).
    """
    if len(data) != PACKET_BYTES:
        hint = " (an Ouster lidar packet? use ouster://HOST?metadata=FILE)" if len(data) > 2 * PACKET_BYTES else ""
        return f"{len(data)} bytes, expected {PACKET_BYTES}{hint}"
    pid = data[-1]
    if pid != fmt.product_id:
        other = PRODUCT_IDS.get(pid)
        named = f" ({other.model})" if other else ""
        return (f"product id 0x{pid:02X}{named}, expected 0x{fmt.product_id:02X} ({fmt.model}): "
                f"wrong model= in the source?")
    if data[-2] not in _MODE_BYTES:
        return f"return mode byte 0x{data[-2]:02X} is none of 0x37/0x38/0x39"
    if data[1200] | data[1201] << 8 | data[1202] << 16 | data[1203] << 24 >= 3_600_000_000:
        return f"timestamp {int.from_bytes(data[1200:1204], 'little')} us is past the hour (at most 3,599,999,999)"
    if data[0:1200:100] != b"\xff" * BLOCKS or data[1:1200:100] not in _BANK_PATTERNS[fmt.n_lasers]:
        allowed = BANK_IDS if fmt.n_lasers == 128 else BANK_IDS[:1]
        for k in range(BLOCKS):
            bank = int.from_bytes(data[100 * k:100 * k + 2], "little")
            if bank not in allowed:
                return f"block {k} id 0x{bank:04X} is not a {fmt.model} block id"
        return f"block ids {data[1:1200:100].hex(' ')} are not in a {fmt.model} layout"
    az = _AZIMUTHS.unpack_from(data)
    # Fast accept: sorted within a span of one step (every VLS-128 packet; wraps and wide
    # VLP-32C packets take the step-by-step test).
    fine = az[-1] - az[0] <= MAX_BLOCK_STEP and az[-1] < 36000 and list(az) == sorted(az)
    if not fine and (max(az) >= 36000 or any((b - a) % 36000 > MAX_BLOCK_STEP for a, b in zip(az, az[1:]))):
        prev = az[0]
        for k, a in enumerate(az):
            if a >= 36000:
                return f"block {k} azimuth {a / 100:.2f} deg is over 360"
            if (a - prev) % 36000 > MAX_BLOCK_STEP:
                return f"block {k} azimuth steps {((a - prev) % 36000) / 100:.2f} deg from the block before"
            prev = a
    return None


class StreamCheck:
    """Packets checked against the stream they arrive in (per packet, in arrival order).

    A packet is refused when its timestamp or its azimuth does not follow from the last packet
    taken: a timestamp more than ``MAX_GAP_S`` ahead or more than ``REORDER_S`` behind, the same
    timestamp again, or an azimuth that is off the head's spin by more than ``AZIMUTH_TOL`` (the
    spin rate is learned from the stream). A stream that really jumps (the sensor restarted, a
    new clock) is taken again after ``RESYNC_PACKETS`` consistent packets in a row.

    Loss and reordering come from the timestamps of the packets taken: packets leave at a fixed
    interval (learned: the smallest step seen), a step of k intervals means k - 1 lost, a packet
    up to ``REORDER_S`` late is reordered (counted, not decoded: its column is behind the
    revolution). A pause longer than ``MAX_LOSS_GAP_S`` is counted as a gap, not as lost packets,
    so the counts stay bounded by what the stream could have held.
    """

    HOUR_US = 3_600_000_000
    MAX_GAP_S = 1.0
    REORDER_S = 0.01
    MAX_LOSS_GAP_S = 0.5
    AZIMUTH_TOL = 300  # 0.01 deg: 3 deg, plus 10 % of the expected step
    RESYNC_PACKETS = 32

    def __init__(self) -> None:
        self.prev_us: int | None = None
        self.prev_az = 0
        self.step_us: float | None = None
        self.rate: float | None = None  # azimuth units (0.01 deg) per us
        self.lost = 0
        self.reordered = 0
        self.refused = 0
        self.gaps = 0
        self.resyncs = 0
        self._chain: tuple[int, int, int] | None = None  # (us, last azimuth, length) of refused packets

    def _signed(self, d: int) -> int:
        d %= self.HOUR_US
        return d - self.HOUR_US if d > self.HOUR_US // 2 else d

    def _why_not(self, us: int, az0: int, prev_us: int, prev_az: int) -> str | None:
        dt = self._signed(us - prev_us)
        if dt > self.MAX_GAP_S * 1e6:
            return f"timestamp jumps {dt / 1e6:.3f} s ahead of the stream"
        if dt < -self.REORDER_S * 1e6:
            return f"timestamp jumps {-dt / 1e6:.3f} s back"
        if dt < 0:
            return "reordered (late) packet"
        if dt == 0:
            return "same timestamp as the packet before"
        if dt > 0 and self.rate is not None and dt < 0.02e6:
            expected = self.rate * dt
            off = (az0 - prev_az - expected + 18000) % 36000 - 18000
            if abs(off) > self.AZIMUTH_TOL + 0.1 * expected:
                return (f"azimuth {az0 / 100:.2f} deg is {off / 100:+.1f} deg off the spin "
                        f"({expected / 100:.2f} deg after {dt} us)")
        return None

    def check(self, data: bytes) -> str | None:
        """None when the packet (already ``check_packet``-ed) follows the stream, else why not."""
        us = data[1200] | data[1201] << 8 | data[1202] << 16 | data[1203] << 24
        az0, az1 = data[2] | data[3] << 8, data[1102] | data[1103] << 8
        prev = self.prev_us
        if prev is None:
            self.prev_us, self.prev_az = us, az1
            return None
        dt = (us - prev) % self.HOUR_US
        if dt > self.HOUR_US // 2:
            dt -= self.HOUR_US
        step = self.step_us
        # The common case, a packet one interval after the last at the spin's azimuth, in a few
        # comparisons; anything else goes through the full rules of _why_not.
        if step is not None and 0 < dt < 1.5 * step and self.rate is not None:
            off = (az0 - self.prev_az - self.rate * dt + 18000) % 36000 - 18000
            if -self.AZIMUTH_TOL < off < self.AZIMUTH_TOL:
                self._chain = None
                self.step_us = 0.99 * step + 0.01 * dt
                self.rate = 0.98 * self.rate + 0.02 * (((az0 - self.prev_az) % 36000) / dt)
                self.prev_us, self.prev_az = us, az1
                return None
        why = self._why_not(us, az0, prev, self.prev_az)
        if why is not None:
            if -self.REORDER_S * 1e6 <= dt < 0:
                self.reordered += 1
                self.lost = max(self.lost - 1, 0)
                return "reordered (late) packet"
            # A stream that jumped for good: taken again after a run of packets consistent with each other.
            c = self._chain
            length = c[2] + 1 if c is not None and self._why_not(us, az0, c[0], c[1]) is None else 1
            self._chain = (us, az1, length)
            if length < self.RESYNC_PACKETS:
                self.refused += 1
                return why
            self.resyncs += 1
            self._chain = None
            self.prev_us, self.prev_az = us, az1
            return None
        self._chain = None
        if dt > 0:
            if step is None or dt < 0.75 * step:
                self.step_us = float(dt)
            elif dt < 1.5 * step:
                self.step_us = 0.99 * step + 0.01 * dt
            elif dt > self.MAX_LOSS_GAP_S * 1e6:
                self.gaps += 1
            else:
                self.lost += int(round(dt / step)) - 1
            if dt < 1.5 * (self.step_us or dt):
                r = ((az0 - self.prev_az) % 36000) / dt
                self.rate = r if self.rate is None else 0.98 * self.rate + 0.02 * r
        self.prev_us, self.prev_az = us, az1
        return None
