"""Disdrometer logs: a CSV with a time column and a rain-rate column (mm/h).

Time: unix seconds (a number) or ISO 8601 text (``2026-01-01T00:00:10Z``,
``2026-01-01 00:00:10.5+01:00``; a time without a zone is taken as UTC). Column names are
configurable. Every row must have both values; times must increase strictly; rates must be finite
and >= 0; every row has as many fields as the header (a short or long row would shift values
into the wrong columns). Each line is one record: a quoted field may hold the delimiter, not a
line break. Any violation (also an unterminated quote or a field over :data:`MAX_FIELD_CHARS`)
raises :class:`~rainfall_core.errors.DataError` naming the file and line. Blank lines and lines
starting with ``#`` are skipped.
"""

from __future__ import annotations

import csv
import math
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from rainfall_core.errors import DataError

#: Longest field accepted (characters): the csv module's own default limit, 128 KiB.
MAX_FIELD_CHARS = 128 * 1024
#: Largest log accepted (bytes), checked before reading: 256 MiB is about 8 million readings,
#: three months of a disdrometer logging every second (the text is held in memory while parsed).
MAX_LOG_BYTES = 256 * 2**20


def parse_time(text: str) -> float:
    """Unix seconds from a number or an ISO 8601 date-time (UTC unless a zone is given)."""
    s = text.strip()
    try:
        v = float(s)
    except ValueError:
        pass
    else:
        if not math.isfinite(v):
            raise ValueError(f"non-finite time {s!r}")
        return v
    if s.endswith(("Z", "z")):
        s = s[:-1] + "+00:00"
    dt = datetime.fromisoformat(s)  # ValueError if not ISO 8601
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return dt.timestamp()


def read_disdrometer_csv(path: str | os.PathLike[str], time_column: str = "time",
                         rate_column: str = "rain_rate_mmh") -> tuple[np.ndarray, np.ndarray]:
    """Read a disdrometer CSV.

    Args:
        path: the CSV file (UTF-8, comma, semicolon or tab separated, header on the first line).
        time_column: name of the time column (unix seconds or ISO 8601).
        rate_column: name of the rain-rate column (mm/h).

    Returns:
        ``(t_s (M,), rate_mmh (M,))`` float64, strictly increasing times.

    A log of OTT Parsivel2 telegrams (one numbered telegram per line, ``io.parsivel``) in place
    of the CSV is read as such (the columns do not apply).
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: disdrometer log not found")
    try:
        size = p.stat().st_size
        if size > MAX_LOG_BYTES:
            raise DataError(f"{p}: disdrometer log of {size / 2**20:.0f} MiB is over the limit of "
                            f"{MAX_LOG_BYTES // 2**20} MiB; split it by session")
        from rainfall_core.io.parsivel import looks_like_telegrams, read_telegram_log
        if looks_like_telegrams(p):
            return read_telegram_log(p)
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise DataError(f"{p}: not a UTF-8 text file") from None
    except OSError as exc:
        raise DataError(f"{p}: cannot read the disdrometer log ({exc.strerror or exc})") from None
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{p}: empty disdrometer log")
    header_line, header_text = lines[0]
    try:
        dialect = csv.Sniffer().sniff(header_text, delimiters=",;\t")
        delim = dialect.delimiter
    except csv.Error:
        delim = ","
    header = [h.strip() for h in _fields(p, header_line, header_text, delim)]
    for col in (time_column, rate_column):
        if col not in header:
            raise DataError(f"{p}:{header_line}: no column '{col}' (columns: {', '.join(header)})")
    it, ir = header.index(time_column), header.index(rate_column)
    times: list[float] = []
    rates: list[float] = []
    for line_no, line in lines[1:]:
        row = _fields(p, line_no, line, delim)
        if len(row) != len(header):
            raise DataError(f"{p}:{line_no}: {len(row)} field(s), the header has {len(header)} "
                            f"({', '.join(header)})")
        if not row[it].strip() or not row[ir].strip():
            raise DataError(f"{p}:{line_no}: missing value in column "
                            f"'{time_column if len(row) <= it or not row[it].strip() else rate_column}'")
        try:
            t = parse_time(row[it])
        except (ValueError, OverflowError):
            raise DataError(f"{p}:{line_no}: time '{row[it].strip()}' is neither unix seconds nor ISO 8601") from None
        try:
            r = float(row[ir])
        except ValueError:
            raise DataError(f"{p}:{line_no}: rain rate '{row[ir].strip()}' is not a number") from None
        if not math.isfinite(r) or r < 0:
            raise DataError(f"{p}:{line_no}: rain rate {r} must be finite and >= 0 mm/h")
        if times and t <= times[-1]:
            what = "duplicate time" if t == times[-1] else "time goes backwards (rows must be sorted)"
            raise DataError(f"{p}:{line_no}: {what}: {row[it].strip()} after {times[-1]!r}")
        times.append(t)
        rates.append(r)
    if not times:
        raise DataError(f"{p}: disdrometer log has a header but no rows")
    return np.asarray(times, dtype=np.float64), np.asarray(rates, dtype=np.float64)


def _fields(path: Path, line_no: int, line: str, delim: str) -> list[str]:
    """The fields of one line; a malformed line (unterminated quote, oversized field) is a DataError."""
    if len(line) > MAX_FIELD_CHARS * 4:
        raise DataError(f"{path}:{line_no}: line of {len(line)} characters is too long for a disdrometer log")
    try:
        rows = list(csv.reader([line], delimiter=delim, strict=True))
    except csv.Error as exc:
        raise DataError(f"{path}:{line_no}: malformed CSV line ({exc})") from None
    row = rows[0] if rows else []
    long = [f for f in row if len(f) > MAX_FIELD_CHARS]
    if long:
        raise DataError(f"{path}:{line_no}: field of {len(long[0])} characters (at most {MAX_FIELD_CHARS})")
    return row
