"""Disdrometer CSV: unix or ISO 8601 times, configurable columns, and every malformed-row message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rainfall_core.errors import DataError
from rainfall_core.io.disdrometer import parse_time, read_disdrometer_csv


def write(tmp_path: Path, text: str, name: str = "d.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_unix_seconds(tmp_path):
    p = write(tmp_path, "time,rain_rate_mmh\n100.0,1.5\n110,2.0\n120.5,0\n")
    t, r = read_disdrometer_csv(p)
    np.testing.assert_array_equal(t, [100.0, 110.0, 120.5])
    np.testing.assert_array_equal(r, [1.5, 2.0, 0.0])


def test_iso_8601_and_configurable_columns(tmp_path):
    p = write(tmp_path, "# Parsivel export\nstamp;intensity_mmh;other\n"
                        "2026-01-01T00:00:00Z;10;x\n2026-01-01 00:00:10.5+00:00;12.5;y\n2026-01-01T01:00:20+01:00;3;z\n"
                        "2026-01-01T00:00:30;4;w\n")
    t, r = read_disdrometer_csv(p, time_column="stamp", rate_column="intensity_mmh")
    np.testing.assert_allclose(t - 1_767_225_600.0, [0.0, 10.5, 20.0, 30.0])
    np.testing.assert_array_equal(r, [10, 12.5, 3, 4])


def test_parse_time_rejects_garbage():
    with pytest.raises(ValueError):
        parse_time("yesterday")
    assert parse_time(" 12.5 ") == 12.5


@pytest.mark.parametrize("body,message", [
    ("time,rain_rate_mmh\n10,1\n5,2\n", r"d.csv:3: time goes backwards"),
    ("time,rain_rate_mmh\n10,1\n10,2\n", r"d.csv:3: duplicate time"),
    ("time,rain_rate_mmh\n10,1\n20,\n", r"d.csv:3: missing value in column 'rain_rate_mmh'"),
    ("time,rain_rate_mmh\n10,1\n,3\n", r"d.csv:3: missing value in column 'time'"),
    ("time,rain_rate_mmh\n10,1\n20,heavy\n", r"d.csv:3: rain rate 'heavy' is not a number"),
    ("time,rain_rate_mmh\n10,1\n20,-1\n", r"d.csv:3: rain rate -1.0 must be finite and >= 0"),
    ("time,rain_rate_mmh\n10,nan\n", r"d.csv:2: rain rate nan"),
    ("time,rain_rate_mmh\nnoon,1\n", r"d.csv:2: time 'noon' is neither unix seconds nor ISO 8601"),
    ("t,rate\n10,1\n", r"d.csv:1: no column 'time' \(columns: t, rate\)"),
    ("", r"d.csv: empty disdrometer log"),
    ("time,rain_rate_mmh\n", r"d.csv: disdrometer log has a header but no rows"),
])
def test_bad_rows_name_file_and_line(tmp_path, body, message):
    with pytest.raises(DataError, match=message):
        read_disdrometer_csv(write(tmp_path, body))


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_disdrometer_csv(tmp_path / "nope.csv")


def test_a_log_over_the_size_limit_is_refused_before_it_is_read(tmp_path):
    from rainfall_core.io.disdrometer import MAX_LOG_BYTES

    p = tmp_path / "huge.csv"
    with open(p, "wb") as f:  # sparse: no disk used, but a size the reader must not load
        f.write(b"time,rain_rate_mmh\n0,1\n")
        f.truncate(MAX_LOG_BYTES + 1)
    with pytest.raises(DataError, match="over the limit of 256 MiB"):
        read_disdrometer_csv(p)
