"""Sources of frames behind one interface, named by one string (``--source`` / ``--live``).

==============================================  ==================================================
``velodyne://HOST:PORT?model=VLS-128``           UDP data packets of a VLS-128 or VLP-32C (any
                                                 return mode); ``&calibration=simulator`` decodes
                                                 with the simulator's beam table,
                                                 ``&calibration=FILE.yml`` with a factory file;
                                                 ``&position_port=8308`` (0: none) for the hour
``ouster://HOST?lidar_port=7502&metadata=FILE``  UDP lidar packets of an Ouster OS sensor (any
                                                 profile of ``io.ouster``), received on this
                                                 machine's address HOST (0.0.0.0: all); FILE is the
                                                 sensor's metadata JSON (Ouster Studio saves it, the
                                                 sensor serves it at /api/v1/sensor/metadata)
``pcap:FILE[?rate=realtime|fast]``               a Velodyne or Ouster pcap recording, replayed at the
                                                 capture's pace (default) or as fast as it decodes;
                                                 an Ouster capture with its metadata beside it
                                                 (FILE.json) or ``&metadata=M.json``; ``&model=``
                                                 (VLS-128, OS-1-64, ...) refuses a capture of
                                                 another sensor
``bag:PATH[?topic=/lidar/points&rate=...]``      a bag's PointCloud2 topic, or a session
                                                 directory's cloud topic (``&recording=NAME``)
==============================================  ==================================================

Every source has ``frames(stop)`` (an iterator of :class:`LiveFrame`, ending when ``stop`` is set
or the recording ends) and ``stats`` (:class:`SourceStats`: packets, refused packets and why,
packets lost by azimuth gaps, reordered packets, frames, seconds since the last packet). Bad
packets, silence and loss are counted and shown, never raised; only what the user must fix
(a port in use, an unknown model, a missing file) raises :class:`ConfigError` before streaming.
"""

from __future__ import annotations

import errno
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from rainfall_core.errors import ConfigError, RainfallError
from rainfall_core.io.packet_decoder import PacketDecoder
from rainfall_core.io.velodyne import (
    DATA_PORT,
    POSITION_PACKET_BYTES,
    POSITION_PORT,
    PacketFormat,
    packet_format,
)

RATES = ("realtime", "fast")
#: Seconds without a packet after which a network source reports itself silent.
SILENT_AFTER_S = 2.0
#: Socket receive buffer asked for (the kernel may grant less): ~0.4 s of a dual-return VLS-128.
RECEIVE_BUFFER_BYTES = 8 * 2**20


@dataclass
class LiveFrame:
    """One revolution: time (unix s, the sensor's), points (x y z intensity ring return_type
    [label]), and the wall time its last packet arrived (monotonic s) for latency figures."""

    t_s: float
    points: np.ndarray
    received_s: float


@dataclass
class SourceStats:
    """Counters every source keeps (JSON-able with ``as_dict``)."""

    kind: str = ""
    description: str = ""
    packets: int = 0
    bytes: int = 0
    rejected_packets: int = 0
    lost_packets: int = 0
    reordered_packets: int = 0
    gaps: int = 0
    damaged: int = 0
    position_packets: int = 0
    frames: int = 0
    last_error: str | None = None
    last_packet_age_s: float | None = None
    silent: bool = False
    ended: bool = False
    message: str = ""
    #: What is wrong with the stream, in an operator's words (None: nothing).
    problem: str | None = None
    _last_packet_mono: float | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        if self._last_packet_mono is not None:
            d["last_packet_age_s"] = round(time.monotonic() - self._last_packet_mono, 3)
        return d


def _query(url: str) -> tuple[str, dict[str, str]]:
    head, _, q = url.partition("?")
    params = {k: v[-1] for k, v in parse_qs(q, keep_blank_values=True).items()}
    return head, params


def _reject_unknown(params: dict, known: tuple[str, ...], spec: str) -> None:
    extra = sorted(set(params) - set(known))
    if extra:
        raise ConfigError(f"source '{spec}': unknown option(s) {', '.join(extra)} (known: {', '.join(known)})")


def _rate(params: dict, spec: str) -> str:
    rate = params.get("rate", "realtime")
    if rate not in RATES:
        raise ConfigError(f"source '{spec}': rate must be one of {', '.join(RATES)}, got '{rate}'")
    return rate


def parse_source(spec: str):
    """The source named by ``spec`` (see the module docstring). ConfigError for a bad name."""
    spec = spec.strip()
    if spec.startswith("velodyne://"):
        u = urlsplit(spec)
        _, params = _query(spec)
        _reject_unknown(params, ("model", "calibration", "position_port"), spec)
        if "model" not in params:
            raise ConfigError(f"source '{spec}': say which sensor: ?model=VLS-128 or ?model=VLP-32C")
        fmt = packet_format(params["model"], where=f"source '{spec}': model=")
        try:
            port = u.port or DATA_PORT
        except ValueError:
            raise ConfigError(f"source '{spec}': the port must be a number in 1..65535") from None
        host = u.hostname or "127.0.0.1"
        pos = params.get("position_port", str(POSITION_PORT))
        if not pos.isdigit() or int(pos) > 65535:
            raise ConfigError(f"source '{spec}': position_port must be a port number (0: none)")
        return UdpSource(host, port, fmt, calibration=params.get("calibration"), position_port=int(pos) or None)
    if spec.startswith("ouster://"):
        u = urlsplit(spec)
        _, params = _query(spec)
        _reject_unknown(params, ("lidar_port", "metadata"), spec)
        if "metadata" not in params:
            raise ConfigError(f"source '{spec}': give the sensor's metadata JSON (&metadata=FILE: Ouster Studio saves "
                              "it beside its recordings, the sensor serves it at http://SENSOR/api/v1/sensor/metadata)")
        try:
            if u.port is not None:
                raise ConfigError(f"source '{spec}': give the port as ?lidar_port=PORT")
        except ValueError:
            raise ConfigError(f"source '{spec}': give the port as ?lidar_port=PORT") from None
        from rainfall_core.io.ouster import load_metadata
        meta = load_metadata(params["metadata"])
        lidar_port = params.get("lidar_port", str(meta.udp_port_lidar))
        if not lidar_port.isdigit() or not 1 <= int(lidar_port) <= 65535:
            raise ConfigError(f"source '{spec}': lidar_port must be a port number in 1..65535")
        return OusterUdpSource(u.hostname or "127.0.0.1", int(lidar_port), meta)
    if spec.startswith("pcap:"):
        head, params = _query(spec[len("pcap:"):])
        _reject_unknown(params, ("rate", "calibration", "metadata", "model"), spec)
        path = Path(head)
        if not path.is_file():
            raise ConfigError(f"source '{spec}': pcap file '{path}' not found")
        from rainfall_core.io.ouster_pcap import sidecar_metadata
        if "metadata" in params or sidecar_metadata(path) is not None:
            if "calibration" in params:
                raise ConfigError(f"source '{spec}': calibration= is for Velodyne captures; an Ouster capture's "
                                  "beams come from its metadata")
            src: PcapSource | OusterPcapSource = OusterPcapSource(path, rate=_rate(params, spec),
                                                                  metadata=params.get("metadata"))
        else:
            src = PcapSource(path, rate=_rate(params, spec), calibration=params.get("calibration"))
        if "model" in params:
            _check_model(src, params["model"], spec)
        return src
    if spec.startswith("bag:"):
        head, params = _query(spec[len("bag:"):])
        _reject_unknown(params, ("topic", "rate", "recording"), spec)
        return BagSource(Path(head), topic=params.get("topic"), recording=params.get("recording"),
                         rate=_rate(params, spec))
    raise ConfigError(f"source '{spec}' is none of velodyne://HOST:PORT?model=..., "
                      "ouster://HOST?lidar_port=7502&metadata=FILE, pcap:FILE, bag:PATH")


def _model_key(name: str) -> str:
    return "".join(c for c in name.lower() if c.isalnum())


def _check_model(src, name: str, spec: str) -> None:
    """Refuse a capture of another sensor than ``?model=`` names (one line naming both)."""
    fmt = src.fmt
    named = {_model_key(name)}
    if _model_key(fmt.model) not in named and _model_key(fmt.sensor) not in named:
        raise ConfigError(f"source '{spec}': {src.path} holds {fmt.model} packets, not {name} (model=)")


def _calibration(value: str | None, fmt: PacketFormat):
    if value is None:
        return None
    if value == "simulator":
        from rainfall_core.io.velodyne import sensor_calibration
        from rainfall_core.simulation import load_sensor
        return sensor_calibration(load_sensor(fmt.sensor))
    import velodyne_decoder as vd
    p = Path(value)
    if not p.is_file():
        raise ConfigError(f"calibration file '{p}' not found (or say calibration=simulator)")
    try:
        return vd.Calibration.read(str(p))
    except Exception as exc:  # noqa: BLE001 - the library's YAML errors
        raise ConfigError(f"{p}: not a Velodyne calibration file ({exc})") from None


def _bind_udp(host: str, port: int, what: str) -> socket.socket:
    """A UDP socket bound to ``host:port``; ConfigError saying in words why it cannot be."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror:
        raise ConfigError(f"cannot receive {what}: the host '{host}' does not resolve (a typo? give this "
                          f"machine's address on the sensor's network, or 0.0.0.0 for every address)") from None
    family, _, _, _, address = infos[0]
    s = socket.socket(family, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        s.bind(address)
    except OSError as exc:
        s.close()
        where = f"UDP {host}:{port}"
        if exc.errno == errno.EADDRINUSE:
            why = ("another program (a driver, VeloView, a second inspector) is using the port; stop it or "
                   "choose another port")
        elif exc.errno == errno.EADDRNOTAVAIL:
            why = f"{host} is not an address of this machine (give its address on the sensor's network, or 0.0.0.0)"
        elif exc.errno == errno.EACCES:
            why = f"port {port} needs administrator rights on this machine; choose a port above 1023"
        else:
            why = exc.strerror or str(exc)
        raise ConfigError(f"cannot receive {what} on {where} ({exc.strerror}): {why}") from None
    s.settimeout(0.2)
    return s


class UdpSource:
    """Velodyne packets from the network (see the module docstring)."""

    def __init__(self, host: str, port: int, fmt: PacketFormat, *, calibration: str | None = None,
                 position_port: int | None = POSITION_PORT) -> None:
        self.fmt = fmt
        self.host, self.port = host, port
        self.decoder = PacketDecoder(fmt, calibration=_calibration(calibration, fmt))
        self.stats = SourceStats(kind="velodyne", description=f"{fmt.model} packets on udp://{host}:{port}")
        self.sock = _bind_udp(host, port, f"{fmt.model} data packets")
        self.pos_sock = None
        self._note = ("" if position_port else
                      "no position port: frame times from the sensor's clock on this host's hour")
        if position_port:
            try:
                self.pos_sock = _bind_udp(host, position_port, "position packets")
                self.pos_sock.setblocking(False)
            except ConfigError as exc:
                # Frame times then come from the host clock: say so, keep going.
                self._note = f"no position packets: {exc}"
        self.stats.message = self._note

    def limit_range(self, max_range_m: float) -> None:
        """Make no points farther than ``max_range_m`` (what the crop and record boxes can hold)."""
        self.decoder.max_range_m = float(max_range_m)

    @property
    def bound_port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()
        if self.pos_sock is not None:
            self.pos_sock.close()

    def _positions(self) -> None:
        if self.pos_sock is None:
            return
        while True:
            try:
                data = self.pos_sock.recv(2048)
            except (TimeoutError, BlockingIOError, OSError):
                return
            self.stats.position_packets += 1
            self.decoder.set_position(data)

    #: Largest datagram read (Velodyne packets are 1206 bytes, Ouster ones up to ~25 kB).
    max_datagram = 2048

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        st = self.stats
        buf = bytearray(self.max_datagram)
        view = memoryview(buf)
        last_pos_check = 0.0
        while not stop.is_set():
            try:
                n = self.sock.recv_into(buf)
            except TimeoutError:
                self._silence()
                continue
            except OSError as exc:
                st.last_error = f"receive failed: {exc.strerror or exc}"
                self._silence()
                continue
            now = time.monotonic()
            st._last_packet_mono = now
            if st.silent or not st.frames:
                st.silent = False
                st.message = self._note
            st.packets += 1
            st.bytes += n
            if now - last_pos_check > 0.5:
                self._positions()
                last_pos_check = now
            out = self.decoder.feed(time.time(), bytes(view[:n]))
            _count(st, self.decoder)
            if out is not None:
                st.frames += 1
                yield LiveFrame(out[0], out[1], time.monotonic())

    def _silence(self) -> None:
        st = self.stats
        age = None if st._last_packet_mono is None else time.monotonic() - st._last_packet_mono
        if age is None or age > SILENT_AFTER_S:
            st.silent = True
            st.message = (f"no packets on udp://{self.host}:{self.port} "
                          f"{'yet' if age is None else f'for {age:.0f} s'}: is the sensor on and sending to "
                          f"this address and port?")


class OusterUdpSource(UdpSource):
    """Ouster lidar packets from the network (see the module docstring); frames by frame id."""

    max_datagram = 65536

    def __init__(self, host: str, port: int, meta) -> None:
        from rainfall_core.io.ouster_decoder import OusterDecoder
        self.fmt = meta
        self.host, self.port = host, port
        self.decoder = OusterDecoder(meta)  # type: ignore[assignment]  # PacketDecoder's interface
        self.stats = SourceStats(kind="ouster", description=f"{meta.model} ({meta.profile.name}) packets on "
                                                            f"udp://{host}:{port}")
        self.sock = _bind_udp(host, port, f"{meta.model} lidar packets")
        self.pos_sock = None
        self._note = ""


def _count(st: SourceStats, dec) -> None:
    """The decoder's counters into the source's stats."""
    st.rejected_packets, st.last_error = dec.rejected, dec.last_error
    st.lost_packets, st.reordered_packets, st.gaps = dec.stream.lost, dec.stream.reordered, dec.stream.gaps
    if dec.rejected and getattr(dec, "mismatch", None) and not dec.accepted:
        st.problem = f"every packet is refused: {dec.mismatch}"
    elif dec.rejected and dec.last_error and "wrong model=" in dec.last_error and not dec.accepted:
        st.problem = (f"every packet is refused: {dec.last_error.split(':')[0]}; the sensor sending is not a "
                      f"{dec.fmt.model} (change ?model= in the source)")
    elif dec.rejected > max(100, dec.accepted // 10):
        st.problem = f"{dec.rejected} of {dec.rejected + dec.accepted} packets refused, last: {dec.last_error}"
    else:
        st.problem = None


def _pace(rate: str, t_s: float, t0: list, stop: threading.Event) -> bool:
    """Sleep until ``t_s`` (recording time) is due on the wall clock; False when stopped."""
    if rate != "realtime":
        return not stop.is_set()
    now = time.monotonic()
    if not t0:
        t0.extend((now, t_s))
        return not stop.is_set()
    due = t0[0] + (t_s - t0[1])
    while due - time.monotonic() > 0:
        if stop.wait(min(0.05, due - time.monotonic())):
            return False
    return True


class PcapSource:
    """A pcap recording replayed (see the module docstring)."""

    #: The packet format: ``io.velodyne.PacketFormat`` (or ``io.ouster.OusterMetadata``, the subclass's).
    fmt: Any

    def __init__(self, path: Path, *, rate: str = "realtime", calibration: str | None = None) -> None:
        from rainfall_core.io.pcap import detect_format
        self.path = path
        try:
            self.fmt = detect_format(path)
        except RainfallError as exc:
            raise ConfigError(str(exc)) from None
        self.rate = rate
        #: Replayed as fast as possible: the live loop processes every frame (no dropping).
        self.lossless = rate == "fast"
        self.calibration = _calibration(calibration, self.fmt)
        self.stats = SourceStats(kind="pcap", description=f"{self.fmt.model} pcap {path} ({rate})")
        self.max_range_m = 250.0

    def limit_range(self, max_range_m: float) -> None:
        """Make no points farther than ``max_range_m`` (what the crop and record boxes can hold)."""
        self.max_range_m = float(max_range_m)

    def close(self) -> None:
        pass

    def _decoder(self):
        return PacketDecoder(self.fmt, calibration=self.calibration, max_range_m=self.max_range_m)

    def _packets(self, damage: list[str]) -> Iterator[tuple[float, bytes]]:
        """(capture time, UDP payload) of the capture; damaged places noted in ``damage``."""
        from rainfall_core.io.pcap import PcapStats, iter_udp
        for t, _port, data in iter_udp(self.path, PcapStats(damage=damage)):
            yield t, data

    def _aside(self, dec, data: bytes) -> bool:
        """Handle a packet that is no data packet (True): Velodyne's position packets."""
        if len(data) != POSITION_PACKET_BYTES:
            return False
        self.stats.position_packets += 1
        dec.set_position(data)
        return True

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        st = self.stats
        dec = self._decoder()
        t0: list = []
        damage: list[str] = []
        try:
            for t, data in self._packets(damage):
                if damage and st.damaged != len(damage):
                    st.damaged = len(damage)
                    st.last_error = damage[-1]
                if not _pace(self.rate, t, t0, stop):
                    return
                st.packets += 1
                st.bytes += len(data)
                st._last_packet_mono = time.monotonic()
                if self._aside(dec, data):
                    continue
                out = dec.feed(t, data)
                _count(st, dec)
                if damage:  # the capture's damage outlasts a packet's refusal in the status
                    st.problem = (f"the capture is damaged in {len(damage)} place(s), the replay skipped them; "
                                  f"last: {damage[-1]}")
                if out is not None:
                    st.frames += 1
                    yield LiveFrame(out[0], out[1], time.monotonic())
            out = dec.finish()
            if out is not None:
                st.frames += 1
                yield LiveFrame(out[0], out[1], time.monotonic())
        except RainfallError as exc:
            st.last_error = str(exc)
        st.ended = True
        st.message = "recording ended"


class OusterPcapSource(PcapSource):
    """An Ouster capture replayed (see the module docstring): its lidar packets (fragments
    reassembled) through the same decoder as the network source."""

    def __init__(self, path: Path, *, rate: str = "realtime", metadata: str | None = None) -> None:
        from rainfall_core.io.ouster_pcap import capture_metadata
        self.path = path
        try:
            self.fmt = capture_metadata(path, metadata)
        except RainfallError as exc:
            raise ConfigError(str(exc)) from None
        self._check_capture()
        self.rate = rate
        self.lossless = rate == "fast"
        self.stats = SourceStats(kind="pcap", description=f"{self.fmt.model} pcap {path} ({rate})")
        self.max_range_m = 250.0

    def _check_capture(self) -> None:
        """The capture's first lidar-sized datagrams must pass the packet checks: a capture of
        another sensor, or the metadata of another one, is refused at once (naming both files)."""
        from rainfall_core.io.ouster import check_packet
        from rainfall_core.io.ouster_pcap import iter_datagrams
        seen: dict[int, int] = {}
        try:
            for k, d in enumerate(iter_datagrams(self.path)):
                if len(d.payload) == self.fmt.packet_bytes:
                    why = check_packet(d.payload, self.fmt)
                    if why is None:
                        return
                    raise ConfigError(f"{self.path}: its lidar packets do not match {self.fmt.where()}: {why}")
                seen[len(d.payload)] = seen.get(len(d.payload), 0) + 1
                if k >= 2000:
                    break
        except RainfallError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(str(exc)) from None
        sizes = ", ".join(f"{n} of {s} bytes" for s, n in sorted(seen.items(), key=lambda kv: -kv[1])[:3]) or "none"
        velodyne = " (Velodyne data packets: not an Ouster capture)" if 1206 in seen else ""
        raise ConfigError(f"{self.path}: no lidar packets of {self.fmt.packet_bytes} bytes ({self.fmt.describe()}, "
                          f"{self.fmt.where()}) in its first datagrams: {sizes}{velodyne}")

    def _decoder(self):
        from rainfall_core.io.ouster_decoder import OusterDecoder
        return OusterDecoder(self.fmt, max_range_m=self.max_range_m)

    def _packets(self, damage: list[str]) -> Iterator[tuple[float, bytes]]:
        from rainfall_core.io.ouster_pcap import iter_datagrams
        from rainfall_core.io.pcap import CaptureBlocks
        blocks = CaptureBlocks(self.path)
        try:
            for d in iter_datagrams(self.path, blocks=blocks):
                while len(damage) < len(blocks.damage):
                    n, off, what, _ = blocks.damage[len(damage)]
                    damage.append(f"{self.path}: record #{n} at byte {off} is damaged ({what}); skipped to the next "
                                  "plausible record")
                yield d.t_s, d.payload
        finally:
            blocks.close()

    def _aside(self, dec, data: bytes) -> bool:
        return len(data) != self.fmt.packet_bytes  # IMU packets and other traffic


class BagSource:
    """A bag's cloud topic replayed (see the module docstring)."""

    def __init__(self, path: Path, *, topic: str | None = None, recording: str | None = None,
                 rate: str = "realtime") -> None:
        from rainfall_core.io.session import is_session_dir, load_session
        if not path.exists():
            raise ConfigError(f"bag or session '{path}' not found")
        self.session = None
        if is_session_dir(path):
            session = load_session(path)
            rec = session.recording(recording) if recording else session.recordings[0]
            self.session = session
            # A rain-only topic is what the features are made of when the session has one.
            path, topic = rec.bag, topic or session.topics.noise or session.topics.cloud
        if topic is None:
            raise ConfigError(f"source 'bag:{path}': say which cloud topic (?topic=/lidar/points)")
        self.path, self.topic, self.rate = path, topic, rate
        self.lossless = rate == "fast"
        #: Whether the topic holds only rain points (noise mode ``none`` then fits).
        self.rain_only = self.session is not None and topic == self.session.topics.noise
        self.stats = SourceStats(kind="bag", description=f"bag {path} topic {topic} ({rate})")

    def close(self) -> None:
        pass

    def frames(self, stop: threading.Event) -> Iterator[LiveFrame]:
        from rainfall_core.io.bags import iter_clouds
        st = self.stats
        t0: list = []
        try:
            for f in iter_clouds(self.path, self.topic):
                if not _pace(self.rate, f.t_s, t0, stop):
                    return
                st.frames += 1
                st.packets += 1
                st._last_packet_mono = time.monotonic()
                yield LiveFrame(f.t_s, f.points, time.monotonic())
        except RainfallError as exc:
            st.last_error = str(exc)
        st.ended = True
        st.message = "recording ended"
