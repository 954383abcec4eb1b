"""The truth table of a simulated session: the true rain rate per lidar frame.

A simulator knows what a real facility does not: the rain rate in the lidar's volume and at the
disdrometer's post at every frame. A session's manifest names the table (``[truth] csv =
"truth.csv"``); :func:`rainfall_core.pipeline.build_problem` carries it into the problem file as
``truth_train`` / ``truth_val`` (the mean over each window's frames, the windowing of ``y``), and
the evaluation scores every model against it too.

CSV layout (header line, one row per frame, times strictly increasing)::

    time,lidar_rate_mmh,disdrometer_rate_mmh
    1772582400.000,15.214,15.198
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from rainfall_core.errors import DataError
from rainfall_core.fileio import atomic_write_text

TIME_COLUMN = "time"
LIDAR_COLUMN = "lidar_rate_mmh"
DISDROMETER_COLUMN = "disdrometer_rate_mmh"
COLUMNS = (TIME_COLUMN, LIDAR_COLUMN, DISDROMETER_COLUMN)
#: Largest truth table read (bytes): a week of frames at 10 Hz.
MAX_TRUTH_BYTES = 512 * 2**20


def write_truth_csv(path: str | os.PathLike[str], t_s: np.ndarray, lidar_mmh: np.ndarray,
                    disdrometer_mmh: np.ndarray) -> None:
    """Write the truth table (``t_s``, rates (F,)) atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for t, a, b in zip(t_s, lidar_mmh, disdrometer_mmh):
        w.writerow([f"{t:.3f}", f"{a:.4f}", f"{b:.4f}"])
    atomic_write_text(path, buf.getvalue())


def read_truth_csv(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_s (F,), lidar_rate_mmh (F,), disdrometer_rate_mmh (F,))`` of a truth table.

    A missing column, a non-number, a negative or non-finite rate or times that do not increase
    raise :class:`DataError` naming the file (and line) and the ``[truth] csv`` key.
    """
    p = Path(path)
    where = f"{p} ([truth] csv)"
    try:
        if p.stat().st_size > MAX_TRUTH_BYTES:
            raise DataError(f"{where}: over {MAX_TRUTH_BYTES // 2**20} MiB")
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{where}: cannot read the truth table ({exc})") from None
    rows = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise DataError(f"{where}: empty truth table") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DataError(f"{where}: no column(s) {', '.join(missing)} (columns: {', '.join(header)})")
    idx = [header.index(c) for c in COLUMNS]
    out: list[list[float]] = [[], [], []]
    for line_no, row in enumerate(rows, start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise DataError(f"{where} line {line_no}: {len(row)} fields, the header has {len(header)}")
        try:
            vals = [float(row[i]) for i in idx]
        except ValueError:
            raise DataError(f"{where} line {line_no}: not a number") from None
        if not all(math.isfinite(v) for v in vals) or vals[1] < 0 or vals[2] < 0:
            raise DataError(f"{where} line {line_no}: rates must be finite and >= 0 mm/h")
        if out[0] and vals[0] <= out[0][-1]:
            raise DataError(f"{where} line {line_no}: time does not increase")
        for k in range(3):
            out[k].append(vals[k])
    if not out[0]:
        raise DataError(f"{where}: the truth table has a header but no rows")
    return tuple(np.asarray(c, dtype=np.float64) for c in out)  # type: ignore[return-value]


def truth_at(path: Path, t_s: np.ndarray, *, recording: str) -> np.ndarray:
    """(F,) true rate in the lidar's volume at the frame times ``t_s`` of ``recording``, linearly
    interpolated; a table whose times do not cover the frames is a :class:`DataError` naming the
    file, the key and the recording."""
    tt, lidar, _ = read_truth_csv(path)
    t = np.asarray(t_s, dtype=np.float64)
    if len(t) == 0:
        return np.zeros(0)
    # A frame may sit half a frame period outside the table's first/last row (rounded stamps).
    slack = 0.5 * float(np.median(np.diff(tt))) if len(tt) > 1 else 0.0
    if t.min() < tt[0] - slack or t.max() > tt[-1] + slack:
        raise DataError(f"{path} ([truth] csv): times {tt[0]:.1f}..{tt[-1]:.1f} s do not cover the frames of "
                        f"recording '{recording}' ({t.min():.1f}..{t.max():.1f} s)")
    return np.interp(t, tt, lidar)
