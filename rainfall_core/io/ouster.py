"""Ouster OS lidar packets: the sensor's metadata JSON, the packet profiles, the checks every
reader applies, the geometry that turns a column's ranges into points, and the encoder the
simulator streams with (``io.ouster_decoder`` assembles packets into frames).

Why not the vendor's ``ouster-sdk``: every release on PyPI pins ``rosbags==0.9.23`` (this project
reads and writes its bags with rosbags 0.11) and ``flask==3.0``/``click<8.1.8``, and ships its
binaries under a freeware EULA beside BSD; installing it would replace the project's bag library.
This module implements the packet format the Ouster firmware user manual documents (and the SDK's
``packet_format`` reads), and is tested against that documented byte layout.

**Profiles** (``lidar_data_format.udp_profile_lidar``), firmware 2.x / 3.x:

=================================  ======  =============================================  ==============
profile                            pixel   range (mm)                                      reflectivity
=================================  ======  =============================================  ==============
``LEGACY`` (firmware < 2.2 default)  12 B   u32 bits 0-19 at byte 0                         u16 at byte 4
``RNG19_RFL8_SIG16_NIR16``          12 B   u32 bits 0-18 at byte 0                         u8 at byte 4
``RNG19_RFL8_SIG16_NIR16_DUAL``     16 B   bits 0-18 of u32 at 0 and at 4 (2nd return)     u8 at 3 and 7
``RNG15_RFL8_NIR8`` (low data rate)  4 B   bits 0-14 of u32 at 0, in 8 mm units             u8 at byte 2
=================================  ======  =============================================  ==============

A LEGACY packet is ``columns_per_packet`` (16) columns of: u64 timestamp (ns), u16 measurement id
(the column's index in the frame, 0..columns_per_frame-1), u16 frame id, u32 encoder count (90112
a turn), H pixels, u32 status (0xFFFFFFFF valid, 0 outside the azimuth window). The other
profiles ("eUDP") put a 32-byte header first (u16 packet type = 1, u16 frame id, u24
initialization id, u40 serial number, shutdown and shot-limiting countdowns), then columns of u64
timestamp, u16 measurement id, u16 status (bit 0: valid) and H pixels, then a 32-byte footer.
Range 0 means no return. All little-endian.

**Geometry** (the firmware user manual's lidar-range-to-XYZ, as the SDK's ``make_xyz_lut``): the
column's encoder angle ``theta_e = 2 pi (1 - m / W)``, the beam's azimuth ``theta_a = -azimuth_deg``
and altitude ``phi = altitude_deg``; direction ``(cos(theta_e + theta_a) cos phi, sin(...) cos phi,
sin phi)``; the beam starts ``n = beam_to_lidar_transform[0, 3]`` mm (``lidar_origin_to_beam_origin_mm``)
out along ``theta_e``; ``lidar_to_sensor_transform`` moves the lidar frame to the sensor frame.
All beams of a column fire at once (no per-laser delays, unlike Velodyne).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import ConfigError
from rainfall_core.settings import DEFAULT_FRAME_RATE_HZ

LIDAR_PORT = 7502
IMU_PORT = 7503
#: Encoder counts per turn in LEGACY packets.
ENCODER_TICKS_PER_REV = 90112
#: eUDP packet type of a lidar data packet.
PACKET_TYPE_LIDAR = 1
EUDP_HEADER_BYTES = 32
EUDP_FOOTER_BYTES = 32
LEGACY_STATUS_VALID = 0xFFFFFFFF
#: Column timestamps above this (ns) are unix time (PTP or GPS synchronised, after 2001-09);
#: below it the sensor counts from its own start (TIME_FROM_INTERNAL_OSC).
UNIX_TIME_MIN_NS = 10**18
#: ``return_type`` of decoded points: the first (strongest) and the second return.
RETURN_FIRST = 1
RETURN_SECOND = 4


@dataclass(frozen=True)
class Profile:
    """A lidar packet profile: bytes per pixel, and per return where range and reflectivity are.

    ``ranges``: per return ``(byte offset of the u32, mask, millimetres per unit)``;
    ``reflectivity``: per return ``(byte offset, numpy type)``.
    """

    name: str
    legacy: bool
    pixel_bytes: int
    ranges: tuple[tuple[int, int, int], ...]
    reflectivity: tuple[tuple[int, str], ...]

    @property
    def returns(self) -> int:
        return len(self.ranges)

    @property
    def max_range_mm(self) -> int:
        _offset, mask, unit = self.ranges[0]
        return mask * unit


PROFILES = {p.name: p for p in (
    Profile("LEGACY", True, 12, ((0, 0xFFFFF, 1),), ((4, "<u2"),)),
    Profile("RNG19_RFL8_SIG16_NIR16", False, 12, ((0, 0x7FFFF, 1),), ((4, "u1"),)),
    Profile("RNG19_RFL8_SIG16_NIR16_DUAL", False, 16, ((0, 0x7FFFF, 1), (4, 0x7FFFF, 1)), ((3, "u1"), (7, "u1"))),
    Profile("RNG15_RFL8_NIR8", False, 4, ((0, 0x7FFF, 8),), ((2, "u1"),)),
)}


def _identity() -> np.ndarray:
    return np.eye(4)


@dataclass(frozen=True, eq=False)
class OusterMetadata:
    """What a sensor's metadata JSON says about its packets and beams (see the module docstring).

    Arrays: ``altitude_deg``, ``azimuth_deg`` (H,) per row (row 0 the highest beam);
    ``beam_to_lidar``, ``lidar_to_sensor`` (4, 4) homogeneous transforms in mm.
    """

    prod_line: str
    prod_sn: str
    fw: str
    init_id: int | None
    profile: Profile
    pixels_per_column: int
    columns_per_packet: int
    columns_per_frame: int
    column_window: tuple[int, int]
    frame_rate_hz: float
    udp_port_lidar: int
    altitude_deg: np.ndarray
    azimuth_deg: np.ndarray
    beam_to_lidar: np.ndarray = field(default_factory=_identity)
    lidar_to_sensor: np.ndarray = field(default_factory=_identity)
    timestamp_mode: str = "TIME_FROM_INTERNAL_OSC"
    #: Where it was read from (the file), for messages.
    source: str = "the Ouster metadata"

    # -- what the rest of the project asks a packet format
    @property
    def model(self) -> str:
        """The sensor as users name it (``OS-1-64``)."""
        return self.prod_line

    @property
    def sensor(self) -> str:
        """The simulator's sensor preset name of this model (``os1-64``)."""
        m = re.match(r"os-?(\d+)-(\d+)", self.prod_line.strip().lower())
        return f"os{m.group(1)}-{m.group(2)}" if m else self.prod_line.strip().lower()

    @property
    def n_lasers(self) -> int:
        return self.pixels_per_column

    @property
    def lidar_mode(self) -> str:
        return f"{self.columns_per_frame}x{self.frame_rate_hz:g}"

    @property
    def column_bytes(self) -> int:
        p = self.profile
        return (16 + 4 if p.legacy else 12) + self.pixels_per_column * p.pixel_bytes

    @property
    def packet_bytes(self) -> int:
        head = 0 if self.profile.legacy else EUDP_HEADER_BYTES + EUDP_FOOTER_BYTES
        return head + self.columns_per_packet * self.column_bytes

    @property
    def packets_per_frame(self) -> int:
        return self.columns_per_frame // self.columns_per_packet

    @property
    def ring(self) -> np.ndarray:
        """(H,) the rank of each row's altitude (0: lowest beam), the project's ``ring``."""
        return np.argsort(np.argsort(self.altitude_deg, kind="stable"), kind="stable").astype(np.uint16)

    def describe(self) -> str:
        return (f"{self.prod_line} {self.lidar_mode} {self.profile.name}, {self.columns_per_packet} columns a packet "
                f"({self.packet_bytes} bytes)")

    def where(self) -> str:
        return self.source


# ---------------------------------------------------------------------------------------------
# Metadata JSON


class _Doc:
    """A JSON object with typed getters naming the file and key on error."""

    def __init__(self, data: Any, where: str, prefix: str = "") -> None:
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: {prefix or 'the file'} is not a JSON object")
        self.data, self.where, self.prefix = data, where, prefix

    def _key(self, k: str) -> str:
        return f"{self.prefix}.{k}" if self.prefix else k

    def has(self, k: str) -> bool:
        return k in self.data

    def sub(self, k: str) -> _Doc:
        if k not in self.data:
            raise ConfigError(f"{self.where}: no '{self._key(k)}' (is this an Ouster sensor metadata file?)")
        return _Doc(self.data[k], self.where, self._key(k))

    def get(self, k: str, default: Any = None) -> Any:
        return self.data.get(k, default)

    def number(self, k: str, default: float | None = None) -> float:
        v = self.data.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise ConfigError(f"{self.where}: '{self._key(k)}' must be a number, got {v!r}")
        return float(v)

    def integer(self, k: str, default: int | None = None) -> int:
        v = self.data.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{self.where}: '{self._key(k)}' must be an integer, got {v!r}")
        return int(v)

    def numbers(self, k: str, n: int | None = None) -> np.ndarray:
        v = self.data.get(k)
        if not isinstance(v, list) or not v or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v):
            raise ConfigError(f"{self.where}: '{self._key(k)}' must be a list of numbers")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)) or (n is not None and len(a) != n):
            raise ConfigError(f"{self.where}: '{self._key(k)}' must hold {n} finite numbers, it holds {len(a)}")
        return a

    def transform(self, k: str) -> np.ndarray:
        return self.numbers(k, 16).reshape(4, 4)


def parse_metadata(data: Any, where: str = "metadata") -> OusterMetadata:
    """An :class:`OusterMetadata` from a metadata JSON object: the nested layout of firmware 2.x and
    later (``beam_intrinsics``, ``lidar_data_format``, ``config_params``, ``sensor_info``,
    ``lidar_intrinsics``) or the flat layout of older firmware and SDKs. ConfigError naming
    ``where`` and the key for anything missing or malformed."""
    doc = _Doc(data, where)
    if doc.has("beam_intrinsics") or doc.has("lidar_data_format"):
        beams, fmt, info = doc.sub("beam_intrinsics"), doc.sub("lidar_data_format"), doc.sub("sensor_info")
        cfg = doc.sub("config_params") if doc.has("config_params") else _Doc({}, where, "config_params")
        lidar = doc.sub("lidar_intrinsics") if doc.has("lidar_intrinsics") else None
        l2s = lidar.transform("lidar_to_sensor_transform") if lidar is not None and lidar.has(
            "lidar_to_sensor_transform") else _identity()
        mode = cfg.get("lidar_mode") or doc.get("lidar_mode")
        init = info.get("initialization_id")
    else:  # flat
        beams = fmt = info = cfg = doc
        if not doc.has("beam_altitude_angles"):
            raise ConfigError(f"{where}: no 'beam_intrinsics' or 'beam_altitude_angles': not an Ouster sensor "
                              "metadata file")
        fmt = doc.sub("data_format") if doc.has("data_format") else _Doc({}, where, "data_format")
        l2s = doc.transform("lidar_to_sensor_transform") if doc.has("lidar_to_sensor_transform") else _identity()
        mode = doc.get("lidar_mode")
        init = doc.get("initialization_id")
    alt = beams.numbers("beam_altitude_angles")
    h = len(alt)
    az = beams.numbers("beam_azimuth_angles", h)
    if beams.has("beam_to_lidar_transform"):
        b2l = beams.transform("beam_to_lidar_transform")
    else:
        b2l = _identity()
        b2l[0, 3] = beams.number("lidar_origin_to_beam_origin_mm", 0.0)
    profile_name = str(fmt.get("udp_profile_lidar") or cfg.get("udp_profile_lidar") or "LEGACY")
    if profile_name not in PROFILES:
        raise ConfigError(f"{where}: udp_profile_lidar '{profile_name}' is not read (known: {', '.join(PROFILES)})")
    if not isinstance(mode, str) or not re.fullmatch(r"\d+x\d+(\.\d+)?", mode):
        raise ConfigError(f"{where}: 'lidar_mode' must be like '1024x10' (columns x frames per second), got {mode!r}")
    w_mode, rate = int(mode.split("x")[0]), float(mode.split("x")[1])
    w = fmt.integer("columns_per_frame", w_mode)
    cpp = fmt.integer("columns_per_packet", int(cfg.get("columns_per_packet", 16)))
    ppc = fmt.integer("pixels_per_column", h)
    if ppc != h:
        raise ConfigError(f"{where}: pixels_per_column is {ppc} but beam_altitude_angles holds {h} beams")
    if w <= 0 or cpp <= 0 or w % cpp or rate <= 0:
        raise ConfigError(f"{where}: columns_per_frame ({w}) must be a positive multiple of columns_per_packet "
                          f"({cpp}) and the frame rate positive")
    win = fmt.get("column_window", [0, w - 1])
    if (not isinstance(win, list) or len(win) != 2 or not all(isinstance(v, int) and 0 <= v < w for v in win)):
        raise ConfigError(f"{where}: column_window must be [first, last] columns within 0..{w - 1}, got {win!r}")
    sn = info.get("prod_sn", doc.get("prod_sn", ""))
    return OusterMetadata(
        prod_line=str(info.get("prod_line", doc.get("prod_line", "OS"))), prod_sn=str(sn if sn is not None else ""),
        fw=str(info.get("build_rev", doc.get("build_rev", ""))),
        init_id=int(init) if isinstance(init, int) and not isinstance(init, bool) else None,
        profile=PROFILES[profile_name], pixels_per_column=h, columns_per_packet=cpp, columns_per_frame=w,
        column_window=(int(win[0]), int(win[1])), frame_rate_hz=rate,
        udp_port_lidar=int(cfg.get("udp_port_lidar") or LIDAR_PORT), altitude_deg=alt, azimuth_deg=az,
        beam_to_lidar=b2l, lidar_to_sensor=l2s,
        timestamp_mode=str(cfg.get("timestamp_mode") or "TIME_FROM_INTERNAL_OSC"), source=where)


#: Largest metadata file read (a real one is ~10-20 kB).
MAX_METADATA_BYTES = 4 * 2**20


def load_metadata(path: str | os.PathLike[str]) -> OusterMetadata:
    """Read an Ouster metadata JSON file (ConfigError naming the file and what is wrong)."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_METADATA_BYTES:
            raise ConfigError(f"{p}: {p.stat().st_size:,} bytes is no Ouster metadata file (at most "
                              f"{MAX_METADATA_BYTES:,})")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: Ouster metadata file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the Ouster metadata file ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{p}: not JSON (line {exc.lineno}: {exc.msg})") from None
    return parse_metadata(data, str(p))


def metadata_dict(meta: OusterMetadata) -> dict[str, Any]:
    """``meta`` as a metadata JSON object in the nested layout of firmware 2.x and later."""
    return {
        "beam_intrinsics": {"beam_altitude_angles": [float(v) for v in meta.altitude_deg],
                            "beam_azimuth_angles": [float(v) for v in meta.azimuth_deg],
                            "beam_to_lidar_transform": [float(v) for v in meta.beam_to_lidar.ravel()],
                            "lidar_origin_to_beam_origin_mm": float(meta.beam_to_lidar[0, 3])},
        "config_params": {"lidar_mode": meta.lidar_mode, "udp_port_lidar": meta.udp_port_lidar,
                          "udp_port_imu": IMU_PORT, "udp_profile_lidar": meta.profile.name,
                          "columns_per_packet": meta.columns_per_packet, "timestamp_mode": meta.timestamp_mode},
        "lidar_data_format": {"columns_per_frame": meta.columns_per_frame,
                              "columns_per_packet": meta.columns_per_packet,
                              "column_window": list(meta.column_window), "pixels_per_column": meta.pixels_per_column,
                              # (destaggered images only: the points come from the angles)
                              "pixel_shift_by_row": _pixel_shift(meta),
                              "udp_profile_lidar": meta.profile.name, "udp_profile_imu": "LEGACY"},
        "lidar_intrinsics": {"lidar_to_sensor_transform": [float(v) for v in meta.lidar_to_sensor.ravel()]},
        # not used here; present so that Ouster's own tools accept the file
        "imu_intrinsics": {"imu_to_sensor_transform": [float(v) for v in np.eye(4).ravel()]},
        "calibration_status": {"reflectivity": {"timestamp": "", "valid": False}},
        "sensor_info": {"prod_line": meta.prod_line, "prod_sn": meta.prod_sn, "build_rev": meta.fw,
                        "initialization_id": meta.init_id, "status": "RUNNING"},
    }


def _pixel_shift(meta: OusterMetadata) -> list[int]:
    """Columns each row lags the row of the most negative beam azimuth (a staggered image's shift)."""
    az = np.asarray(meta.azimuth_deg, float)
    return [int(v) for v in np.rint((az - az.min()) / 360.0 * meta.columns_per_frame)]


# ---------------------------------------------------------------------------------------------
# Packet layout


def column_dtype(meta: OusterMetadata) -> np.dtype:
    """One column of a packet: ``timestamp`` (ns), ``measurement_id``, ``status``, ``pixels`` (H,
    pixel bytes) and, in LEGACY, ``frame_id`` and ``encoder``."""
    p, h = meta.profile, meta.pixels_per_column
    px = ("u1", (h, p.pixel_bytes))
    if p.legacy:
        return np.dtype({"names": ["timestamp", "measurement_id", "frame_id", "encoder", "pixels", "status"],
                         "formats": ["<u8", "<u2", "<u2", "<u4", px, "<u4"],
                         "offsets": [0, 8, 10, 12, 16, 16 + h * p.pixel_bytes], "itemsize": meta.column_bytes})
    return np.dtype({"names": ["timestamp", "measurement_id", "status", "pixels"],
                     "formats": ["<u8", "<u2", "<u2", px], "offsets": [0, 8, 10, 12], "itemsize": meta.column_bytes})


def packet_dtype(meta: OusterMetadata) -> np.dtype:
    """A whole lidar packet: ``columns`` (columns_per_packet,) and, eUDP, the header fields."""
    col = column_dtype(meta)
    cpp = meta.columns_per_packet
    if meta.profile.legacy:
        return np.dtype({"names": ["columns"], "formats": [(col, (cpp,))], "offsets": [0],
                         "itemsize": meta.packet_bytes})
    return np.dtype({"names": ["packet_type", "frame_id", "init_id", "prod_sn", "columns"],
                     "formats": ["<u2", "<u2", ("u1", (3,)), ("u1", (5,)), (col, (cpp,))],
                     "offsets": [0, 2, 4, 7, EUDP_HEADER_BYTES], "itemsize": meta.packet_bytes})


def _le(a: np.ndarray) -> np.ndarray:
    """(..., n) uint8 little-endian bytes -> (...) uint64."""
    out = np.zeros(a.shape[:-1], np.uint64)
    for k in range(a.shape[-1]):
        out |= a[..., k].astype(np.uint64) << np.uint64(8 * k)
    return out


def packet_frame_ids(pk: np.ndarray, meta: OusterMetadata) -> np.ndarray:
    """(P,) frame id of each packet (``packet_dtype`` records)."""
    return (pk["columns"]["frame_id"][:, 0] if meta.profile.legacy else pk["frame_id"]).astype(np.int64)


def column_valid(cols: np.ndarray, meta: OusterMetadata) -> np.ndarray:
    """(...) bool: the column holds measurements (inside the azimuth window)."""
    if meta.profile.legacy:
        return cols["status"] == LEGACY_STATUS_VALID
    return (cols["status"] & 1).astype(bool)


def _serial(meta: OusterMetadata) -> int | None:
    return int(meta.prod_sn) if meta.prod_sn.isdigit() and int(meta.prod_sn) < 2**40 else None


#: Reasons of ``packet_checks``: 0 fine.
REASONS = {1: "packet type is not 1 (lidar data)", 2: "initialization id is not the metadata's",
           3: "serial number is not the metadata's", 4: "measurement ids are not one packet's consecutive columns",
           5: "a column status is neither valid nor outside the window", 6: "column frame ids differ",
           7: "an encoder count does not match its measurement id", 8: "column timestamps go back",
           9: "a valid column has no timestamp"}


def packet_checks(pk: np.ndarray, meta: OusterMetadata) -> np.ndarray:
    """(P,) int8 reason codes (``REASONS``) of packets of the metadata's size, in bulk."""
    cols = pk["columns"]
    code = np.zeros(len(pk), np.int8)
    cpp, w = meta.columns_per_packet, meta.columns_per_frame
    mid = cols["measurement_id"].astype(np.int64)
    valid = column_valid(cols, meta)
    ts = cols["timestamp"]
    tsv = np.where(valid, ts, 0).astype(np.uint64)
    running = np.maximum.accumulate(tsv, axis=1)
    checks = [(9, (valid & (ts == 0)).any(axis=1)), (8, (valid & (ts < running)).any(axis=1))]
    if meta.profile.legacy:
        status = cols["status"]
        ticks = ENCODER_TICKS_PER_REV // w
        checks += [(7, (valid & (cols["encoder"].astype(np.int64) != mid * ticks)).any(axis=1)),
                   (6, (cols["frame_id"] != cols["frame_id"][:, :1]).any(axis=1)),
                   (5, ((status != LEGACY_STATUS_VALID) & (status != 0)).any(axis=1))]
    checks.append((4, (mid[:, :1] % cpp != 0).ravel() | (mid[:, :1] >= w).ravel()
                   | (mid != mid[:, :1] + np.arange(cpp)).any(axis=1)))
    if not meta.profile.legacy:
        sn = _serial(meta)
        if sn is not None:
            checks.append((3, _le(pk["prod_sn"]) != np.uint64(sn)))
        if meta.init_id is not None:
            checks.append((2, _le(pk["init_id"]) != np.uint64(meta.init_id)))
        checks.append((1, pk["packet_type"] != PACKET_TYPE_LIDAR))
    for c, bad in checks:
        code[bad] = c  # the last assignment wins: the most basic reason is named
    return code


def check_packet(data: bytes, meta: OusterMetadata) -> str | None:
    """Why ``data`` is not a lidar packet of the sensor ``meta`` describes (None when it is one)."""
    n = meta.packet_bytes
    if len(data) != n:
        hint = " (a Velodyne data packet: use velodyne:// or give that sensor's source)" if len(data) == 1206 else ""
        return (f"{len(data)} bytes, expected {n} for {meta.describe()}: the packets do not match "
                f"{meta.where()}{hint}")
    pk = np.frombuffer(data, dtype=packet_dtype(meta), count=1)
    c = int(packet_checks(pk, meta)[0])
    if c == 0:
        return None
    if c in (2, 3):
        got = int(_le(pk["init_id" if c == 2 else "prod_sn"])[0])
        want = meta.init_id if c == 2 else meta.prod_sn
        what = "initialization id" if c == 2 else "serial number"
        return (f"{what} {got} in the packet, {want} in {meta.where()}: the metadata belongs to another sensor "
                "(or to another start of it)")
    return REASONS[c]


# ---------------------------------------------------------------------------------------------
# Geometry


@dataclass(frozen=True, eq=False)
class XyzLut:
    """Per pixel (H, W, 3): unit ``direction`` and ``offset`` (m) in the sensor frame, so that a
    range r (mm) is the point ``r * 1e-3 * direction + offset``."""

    direction: np.ndarray
    offset: np.ndarray


def xyz_lut(meta: OusterMetadata) -> XyzLut:
    """The lookup table of the module docstring's geometry."""
    h, w = meta.pixels_per_column, meta.columns_per_frame
    theta_e = 2.0 * np.pi * (1.0 - np.arange(w) / w)                       # (W,)
    theta_a = -np.radians(meta.azimuth_deg)                                # (H,)
    phi = np.radians(meta.altitude_deg)                                    # (H,)
    ang = theta_e[None, :] + theta_a[:, None]
    d = np.stack([np.cos(ang) * np.cos(phi)[:, None], np.sin(ang) * np.cos(phi)[:, None],
                  np.broadcast_to(np.sin(phi)[:, None], (h, w))], axis=-1)  # (H, W, 3)
    n = float(meta.beam_to_lidar[0, 3])
    nz = float(meta.beam_to_lidar[2, 3])
    dist = math.hypot(n, nz) if nz != 0 else n
    off = np.stack([np.broadcast_to(np.cos(theta_e)[None, :] * n, (h, w)) - d[..., 0] * dist,
                    np.broadcast_to(np.sin(theta_e)[None, :] * n, (h, w)) - d[..., 1] * dist,
                    -d[..., 2] * dist + nz], axis=-1)
    rot, trans = meta.lidar_to_sensor[:3, :3], meta.lidar_to_sensor[:3, 3]
    d = d @ rot.T
    off = off @ rot.T + trans
    return XyzLut(direction=d, offset=off * 1e-3)


def decode_packets(pk: np.ndarray, meta: OusterMetadata, lut: XyzLut, *, max_range_m: float = np.inf) -> np.ndarray:
    """The points (``io.velodyne.DECODED_DTYPE``) of lidar packets (``packet_dtype`` records, one
    frame): every return of every valid column with a range within ``max_range_m``."""
    from rainfall_core.io.velodyne import DECODED_DTYPE

    cols = pk["columns"].reshape(-1)
    cols = cols[column_valid(cols, meta)]
    if not len(cols):
        return np.zeros(0, DECODED_DTYPE)
    m = cols["measurement_id"].astype(np.int64)
    px = cols["pixels"]  # (C, H, pixel bytes)
    ring = meta.ring
    parts = []
    for r, ((roff, mask, unit), (foff, ftype)) in enumerate(zip(meta.profile.ranges, meta.profile.reflectivity)):
        raw = px[..., roff:roff + 4].copy().view("<u4")[..., 0]
        rng = (raw & np.uint32(mask)).astype(np.int64) * unit  # (C, H) mm
        keep = (rng > 0) & (rng <= max_range_m * 1e3)
        ci, hi = np.nonzero(keep)
        if not len(ci):
            continue
        refl = np.ascontiguousarray(px[ci, hi, foff:foff + np.dtype(ftype).itemsize]).view(ftype).ravel()
        col = m[ci]
        rr = rng[ci, hi].astype(np.float64) * 1e-3
        xyz = rr[:, None] * lut.direction[hi, col] + lut.offset[hi, col]
        out = np.empty(len(ci), DECODED_DTYPE)
        out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        out["intensity"] = refl
        out["ring"] = ring[hi]
        out["return_type"] = RETURN_FIRST if r == 0 else RETURN_SECOND
        parts.append(out)
    return np.concatenate(parts) if parts else np.zeros(0, DECODED_DTYPE)


# ---------------------------------------------------------------------------------------------
# Encoding (the simulator as an Ouster sensor)


@dataclass
class OusterGrid:
    """A frame on the sensor's pixel grid: ``range_mm`` (W, H, R) uint32 (0 no return) and
    ``reflectivity`` (W, H, R) uint16, R = the profile's returns (0 the strongest); ``unplaced``:
    points that fell on no pixel or beyond the profile's range field."""

    range_mm: np.ndarray
    reflectivity: np.ndarray
    unplaced: int


def frame_to_grid(points: np.ndarray, sensor: Any, meta: OusterMetadata) -> OusterGrid:
    """Place a simulated sensor-frame cloud (x y z intensity ring) on the grid of ``meta``.

    The simulator's ``sensor`` fires laser ``l`` (row ``l`` of the metadata) at angle ``2 pi k /
    steps + azimuth_offset_rad[l]``; column ``k`` goes out as measurement id ``-k mod W`` (the
    encoder turns clockwise). Of the echoes of one pixel the strongest is return 0 and the next
    one return 1 (dual profile); weaker ones have no slot.
    """
    h, w = meta.pixels_per_column, meta.columns_per_frame
    if len(points) == 0:
        return _place(meta, *(np.zeros(0, np.int64),) * 2, np.zeros(0), np.zeros(0))
    laser_of_ring = np.argsort(np.asarray(sensor.elevation_rad), kind="stable")
    ring = points["ring"].astype(np.int64)
    laser = laser_of_ring[np.minimum(ring, h - 1)]
    x, y, z = (points[k].astype(np.float64) for k in ("x", "y", "z"))
    angle = np.arctan2(y, x) - np.asarray(sensor.azimuth_offset_rad)[laser]
    k = np.rint(angle * w / (2 * np.pi)).astype(np.int64) % w
    laser = np.where(ring < h, laser, -1)
    return _place(meta, (-k) % w, laser, np.sqrt(x * x + y * y + z * z), points["intensity"])


def beams_to_grid(beam: np.ndarray, range_m: np.ndarray, intensity: np.ndarray, sensor: Any,
                  meta: OusterMetadata) -> OusterGrid:
    """Place echoes given by the simulator's beam (firing-major ``column * L + laser``), range (m)
    and reflectivity on the grid (no coordinate inversion); the rules of :func:`frame_to_grid`."""
    beam = np.asarray(beam, dtype=np.int64)
    n_l, w = meta.pixels_per_column, meta.columns_per_frame
    laser = np.where((beam >= 0) & (beam < w * n_l), beam % n_l, -1)
    return _place(meta, (-(beam // n_l)) % w, laser, np.asarray(range_m, np.float64), intensity)


def _place(meta: OusterMetadata, col: np.ndarray, laser: np.ndarray, range_m: np.ndarray,
           intensity: Any) -> OusterGrid:
    """Echoes (measurement id, row, range m, reflectivity) on the grid, strongest first per pixel."""
    w, h, n_ret = meta.columns_per_frame, meta.pixels_per_column, meta.profile.returns
    rng = np.zeros((w, h, n_ret), np.uint32)
    refl = np.zeros((w, h, n_ret), np.uint16)
    if len(col) == 0:
        return OusterGrid(rng, refl, 0)
    unit = meta.profile.ranges[0][2]
    mm = np.rint(np.asarray(range_m, np.float64) * 1e3 / unit).astype(np.int64) * unit
    ok = (laser >= 0) & (mm > 0) & (mm <= meta.profile.max_range_mm)
    top = 65535 if meta.profile.reflectivity[0][1] == "<u2" else 255
    inten = np.clip(np.rint(np.asarray(intensity, np.float64)), 0, top).astype(np.int64)
    col, laser, mm, inten = col[ok], laser[ok], mm[ok], inten[ok]
    cell = col * h + laser
    order = np.lexsort((-inten, cell))  # per pixel, strongest first
    cell, col, laser, mm, inten = cell[order], col[order], laser[order], mm[order], inten[order]
    first = np.r_[True, cell[1:] != cell[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(cell)), 0))
    rank = np.arange(len(cell)) - start
    slot = rank < n_ret
    rng[col[slot], laser[slot], rank[slot]] = mm[slot]
    refl[col[slot], laser[slot], rank[slot]] = inten[slot]
    return OusterGrid(rng, refl, int((~ok).sum()))


def encode_frame(grid: OusterGrid, meta: OusterMetadata, *, frame_id: int, frame_start_s: float) -> tuple[
        np.ndarray, np.ndarray]:
    """The lidar packets of one frame: ``(packets (P, packet bytes) uint8, send_times_s (P,))``.

    Column ``m`` is measured at ``frame_start_s + m / (W * frame rate)`` (its timestamp, unix ns as
    a PTP-synchronised sensor reports); columns outside the azimuth window are sent empty with
    status 0, as the sensor does.
    """
    w, h, cpp = meta.columns_per_frame, meta.pixels_per_column, meta.columns_per_packet
    n_p = w // cpp
    pk = np.zeros(n_p, dtype=packet_dtype(meta))
    cols = pk["columns"]
    m = np.arange(w).reshape(n_p, cpp)
    t_col = frame_start_s + m / (w * meta.frame_rate_hz)
    cols["timestamp"] = np.round(t_col * 1e9).astype(np.uint64)
    cols["measurement_id"] = m
    lo, hi = meta.column_window
    inside = (m >= lo) & (m <= hi) if lo <= hi else (m >= lo) | (m <= hi)
    px = np.zeros((n_p, cpp, h, meta.profile.pixel_bytes), np.uint8)
    for r, ((roff, mask, unit), (foff, ftype)) in enumerate(zip(meta.profile.ranges, meta.profile.reflectivity)):
        units = (grid.range_mm[..., r].reshape(n_p, cpp, h) // unit).astype(np.uint32) & np.uint32(mask)
        units = np.where(inside[..., None], units, 0).astype("<u4")
        # Another field may share the word's upper bits (LB: reflectivity): OR the range in.
        word = px[..., roff:roff + 4].copy().view("<u4")[..., 0] | units
        px[..., roff:roff + 4] = word.astype("<u4")[..., None].view(np.uint8)
        rv = np.where(inside[..., None], grid.reflectivity[..., r].reshape(n_p, cpp, h), 0).astype(ftype)
        size = np.dtype(ftype).itemsize
        px[..., foff:foff + size] = rv[..., None].view(np.uint8)
    cols["pixels"] = px
    if meta.profile.legacy:
        cols["frame_id"] = frame_id & 0xFFFF
        cols["encoder"] = m * (ENCODER_TICKS_PER_REV // w)
        cols["status"] = np.where(inside, LEGACY_STATUS_VALID, 0)
    else:
        pk["packet_type"] = PACKET_TYPE_LIDAR
        pk["frame_id"] = frame_id & 0xFFFF
        init = meta.init_id or 0
        pk["init_id"] = np.array([(init >> (8 * k)) & 0xFF for k in range(3)], np.uint8)
        sn = _serial(meta) or 0
        pk["prod_sn"] = np.array([(sn >> (8 * k)) & 0xFF for k in range(5)], np.uint8)
        cols["status"] = inside.astype(np.uint16)
    raw = np.frombuffer(pk.tobytes(), np.uint8).reshape(n_p, meta.packet_bytes)
    return raw, t_col[:, 0]


def simulated_metadata(sensor: Any, *, profile: str = "RNG19_RFL8_SIG16_NIR16", columns_per_packet: int = 16,
                       frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ, prod_sn: str = "122200000001",
                       init_id: int = 7) -> OusterMetadata:
    """The metadata of the simulator's Ouster ``sensor`` (``simulation.SensorModel``): its beams'
    altitudes and azimuths (row ``l`` = laser ``l``), all from one origin (the simulator casts
    every beam from the sensor's origin, so no beam offset and an identity lidar-to-sensor
    transform), timestamps as a PTP-synchronised sensor."""
    w = int(sensor.azimuth_steps)
    name = str(getattr(sensor, "name", "os1-64"))
    m = re.match(r"os(\d+)-(\d+)", name.lower())
    prod_line = f"OS-{m.group(1)}-{m.group(2)}" if m else name.upper()
    return OusterMetadata(prod_line=prod_line, prod_sn=prod_sn, fw="simulated", init_id=init_id,
                          profile=PROFILES[profile], pixels_per_column=int(sensor.n_lasers),
                          columns_per_packet=columns_per_packet, columns_per_frame=w, column_window=(0, w - 1),
                          frame_rate_hz=frame_rate_hz, udp_port_lidar=LIDAR_PORT,
                          altitude_deg=np.degrees(np.asarray(sensor.elevation_rad, float)),
                          azimuth_deg=-np.degrees(np.asarray(sensor.azimuth_offset_rad, float)),
                          timestamp_mode="TIME_FROM_PTP_1588")
