"""Live disdrometer readers: Parsivel2 telegrams over a serial port or TCP, a telegram log or a
CSV that another program appends to.

=====================================  ============================================================
``serial:PORT[?baud=19200]``            telegrams from a serial port (pyserial: ``/dev/ttyUSB0``,
                                        or any pyserial URL such as ``loop://``)
``tcp://HOST:PORT``                     telegrams from a TCP server (a serial-to-Ethernet
                                        converter, OTT netDL); reconnects when it drops
``telegrams:FILE``                      a telegram log being written (followed like ``tail -f``)
``csv:FILE[?time=time&rate=rain_rate_mmh]``  a CSV being appended to (followed)
=====================================  ============================================================

``poll()`` returns the readings that arrived since the last call as ``[(t_s, rate_mmh)]`` and
never blocks for long. Garbage (a telegram that does not parse, a non-ASCII burst, an
impossible rate) is counted in ``stats.rejected`` with the reason in ``stats.last_error``, never
raised. A telegram without a time (fields 20/21) is stamped with the arrival time. Input is read
in bounded pieces: a line longer than ``parsivel.MAX_LINE_BYTES`` is dropped as garbage.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from urllib.parse import parse_qs

from rainfall_core.errors import ConfigError, RainfallError
from rainfall_core.io.parsivel import MAX_LINE_BYTES, parse_telegram


@dataclass
class DisdrometerStats:
    description: str = ""
    readings: int = 0
    rejected: int = 0
    last_error: str | None = None
    last_rate_mmh: float | None = None
    last_reading_t_s: float | None = None
    connected: bool = False

    def as_dict(self) -> dict:
        return asdict(self)


class _LineBuffer:
    """Bytes in, complete lines out; an over-long line is dropped and reported."""

    def __init__(self) -> None:
        self.buf = b""
        self.overflow = False

    def feed(self, data: bytes) -> tuple[list[bytes], bool]:
        self.buf += data
        lines = []
        dropped = False
        while True:
            cut = min((i for i in (self.buf.find(b"\n"), self.buf.find(b"\r")) if i >= 0), default=-1)
            if cut < 0:
                break
            line, self.buf = self.buf[:cut], self.buf[cut + 1:]
            if self.overflow:
                self.overflow = False
                continue
            if line.strip():
                lines.append(line)
        if len(self.buf) > MAX_LINE_BYTES:
            self.buf = b""
            self.overflow = True
            dropped = True
        return lines, dropped


class TelegramReader:
    """Telegrams from a byte stream (``read(n) -> bytes`` returning quickly), e.g. a pyserial port."""

    def __init__(self, port, description: str, *, reopen=None) -> None:
        self.port = port
        self.reopen = reopen
        self.lines = _LineBuffer()
        self.stats = DisdrometerStats(description=description, connected=port is not None)

    def _take(self, line: bytes) -> tuple[float, float] | None:
        st = self.stats
        try:
            tg = parse_telegram(line, where=st.description)
        except RainfallError as exc:
            st.rejected += 1
            st.last_error = str(exc)
            return None
        t = tg.t_s if tg.t_s is not None else time.time()
        st.readings += 1
        st.last_rate_mmh, st.last_reading_t_s = tg.rate_mmh, t
        return t, tg.rate_mmh

    def _feed(self, data: bytes) -> list[tuple[float, float]]:
        """The readings of the complete telegrams in ``data`` (with what came before); an
        over-long line is counted as refused."""
        st = self.stats
        lines, dropped = self.lines.feed(data)
        if dropped:
            st.rejected += 1
            st.last_error = f"{st.description}: a line over {MAX_LINE_BYTES} bytes (garbage on the line?)"
        return [r for r in map(self._take, lines) if r is not None]

    def poll(self) -> list[tuple[float, float]]:
        st = self.stats
        if self.port is None and self.reopen is not None:
            self.port = self.reopen()
            st.connected = self.port is not None
            if self.port is None:
                return []
        out = []
        for _ in range(64):  # bounded work per call
            try:
                n = self.port.in_waiting
                if not n:
                    break
                data = self.port.read(min(n, 4096))
            except Exception as exc:  # noqa: BLE001 - pyserial raises SerialException/OSError
                st.last_error = f"read failed: {exc}"
                st.connected = False
                try:
                    self.port.close()
                except Exception:  # noqa: BLE001
                    pass
                self.port = None
                break
            if not data:
                break
            out.extend(self._feed(data))
        return out

    def close(self) -> None:
        if self.port is not None:
            self.port.close()


class FollowedFile:
    """A file another program appends to, read from where we stopped (or from the start)."""

    def __init__(self, path: Path, *, from_start: bool = True) -> None:
        self.path = path
        self.pos = 0 if from_start else (path.stat().st_size if path.exists() else 0)

    def read_new(self) -> bytes:
        try:
            size = self.path.stat().st_size
        except OSError:
            return b""
        if size < self.pos:  # truncated or replaced: start again
            self.pos = 0
        if size == self.pos:
            return b""
        with open(self.path, "rb") as f:
            f.seek(self.pos)
            data = f.read(min(size - self.pos, 1 << 20))
        self.pos += len(data)
        return data


class TelegramLogReader(TelegramReader):
    def __init__(self, path: Path) -> None:
        self.file = FollowedFile(path)
        super().__init__(None, f"telegram log {path}")
        self.stats.connected = True

    def poll(self) -> list[tuple[float, float]]:
        return self._feed(self.file.read_new())

    def close(self) -> None:
        pass


class CsvFollower:
    """A disdrometer CSV (``time``, ``rain_rate_mmh``) being appended to."""

    def __init__(self, path: Path, time_column: str = "time", rate_column: str = "rain_rate_mmh") -> None:
        self.file = FollowedFile(path)
        self.lines = _LineBuffer()
        self.header: list[str] | None = None
        self.tcol, self.rcol = time_column, rate_column
        self.last_t: float | None = None
        self.stats = DisdrometerStats(description=f"CSV {path}", connected=True)

    def poll(self) -> list[tuple[float, float]]:
        from rainfall_core.io.disdrometer import parse_time
        st = self.stats
        out = []
        lines, _ = self.lines.feed(self.file.read_new())
        for raw in lines:
            text = raw.decode("utf-8", errors="replace").strip()
            if text.startswith("#"):
                continue
            row = next(csv.reader(io.StringIO(text), delimiter=";" if ";" in text else ","))
            if self.header is None:
                self.header = [c.strip() for c in row]
                if self.tcol not in self.header or self.rcol not in self.header:
                    st.last_error = (f"{st.description}: header has no '{self.tcol}' and '{self.rcol}' columns "
                                     f"(has {', '.join(self.header)})")
                    self.header = None
                continue
            try:
                t = parse_time(row[self.header.index(self.tcol)])
                r = float(row[self.header.index(self.rcol)])
                if not r >= 0:
                    raise ValueError(f"rate {r}")
                if self.last_t is not None and t <= self.last_t:
                    raise ValueError("time not after the previous row's")
            except (ValueError, IndexError, RainfallError) as exc:
                st.rejected += 1
                st.last_error = f"{st.description}: row '{text[:60]}': {exc}"
                continue
            self.last_t = t
            st.readings += 1
            st.last_rate_mmh, st.last_reading_t_s = r, t
            out.append((t, r))
        return out

    def close(self) -> None:
        pass


def open_disdrometer(spec: str):
    """The live disdrometer reader named by ``spec`` (see the module docstring)."""
    head, _, q = spec.partition("?")
    params = {k: v[-1] for k, v in parse_qs(q).items()}
    if head.startswith("serial:"):
        import serial
        port = head[len("serial:"):]
        try:
            baud = int(params.get("baud", "19200"))
        except ValueError:
            raise ConfigError(f"disdrometer '{spec}': baud must be a number") from None
        try:
            dev = serial.serial_for_url(port, baudrate=baud, timeout=0)
        except (serial.SerialException, ValueError) as exc:
            raise ConfigError(f"disdrometer '{spec}': cannot open serial port {port}: {exc}") from None
        return TelegramReader(dev, f"Parsivel on {port}")
    if head.startswith("tcp://"):
        import serial
        url = "socket://" + head[len("tcp://"):]

        def connect():
            try:
                return serial.serial_for_url(url, timeout=0)
            except (serial.SerialException, ValueError, OSError):
                return None

        return TelegramReader(connect(), f"Parsivel on {head}", reopen=connect)
    if head.startswith("telegrams:"):
        return TelegramLogReader(Path(head[len("telegrams:"):]))
    if head.startswith("csv:"):
        return CsvFollower(Path(head[len("csv:"):]), params.get("time", "time"), params.get("rate", "rain_rate_mmh"))
    raise ConfigError(f"disdrometer '{spec}' is none of serial:PORT, tcp://HOST:PORT, telegrams:FILE, csv:FILE")
