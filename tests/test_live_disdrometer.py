"""Parsivel2 telegrams: parser, serial (pyserial loop://), TCP, followed logs and CSVs, garbage."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from rainfall_core.errors import DataError
from rainfall_core.io.disdrometer import read_disdrometer_csv
from rainfall_core.io.parsivel import format_telegram, parse_telegram
from rainfall_core.live.disdrometer import open_disdrometer

T0 = 1772582400.0


def test_parse_numbered_telegram():
    tg = parse_telegram("\x0201:0012.345;02:0003.21;03:61;11:00342;18:0;20:00:00:10;21:04.03.2026;\x03\r\n")
    assert tg.rate_mmh == pytest.approx(12.345)
    assert tg.amount_mm == pytest.approx(3.21)
    assert tg.particles == 342 and tg.status == 0
    assert tg.t_s == T0 + 10
    assert tg.fields["03"] == "61"
    plain = parse_telegram("0001.500;00012;", fields=("01", "11"))
    assert plain.rate_mmh == 1.5 and plain.particles == 12 and plain.t_s is None


@pytest.mark.parametrize("line,reason", [
    ("02:0003.21;11:00342;", "no field 01"),
    ("01:abc;", "field 01 is 'abc'"),
    ("01:-5.0;", "outside 0..1200"),
    ("01:5.0;20:25:00:00;21:04.03.2026;", "not a valid time"),
    ("01:5.0;20:12:00:00;21:2026-03-04;", "field 21 sensor date"),
    ("hello world", "no measured value number"),
    (b"\xff\xfe\x00garbage", "not an ASCII telegram"),
])
def test_garbage_telegrams_are_named(line, reason):
    with pytest.raises(DataError, match=reason):
        parse_telegram(line, where="test")


def test_serial_loop_reader_counts_garbage():
    reader = open_disdrometer("serial:loop://?baud=19200")
    port = reader.port
    port.write(format_telegram(T0, 10.0).encode())
    port.write(b"\x00\xff random noise on the line\r\n")
    port.write(format_telegram(T0 + 10, 12.5).encode()[:20])  # half a telegram ...
    assert [r for _, r in reader.poll()] == [10.0]
    port.write(format_telegram(T0 + 10, 12.5).encode()[20:])  # ... and the rest
    assert reader.poll() == [(T0 + 10, 12.5)]
    assert reader.stats.readings == 2 and reader.stats.rejected == 1
    assert "no measured value number" in reader.stats.last_error or "ASCII" in reader.stats.last_error
    for _ in range(5):  # an endless line (loop:// holds 4 kB at a time): dropped, memory bounded
        port.write(b"x" * 4000)
        reader.poll()
    assert reader.stats.rejected == 2 and len(reader.lines.buf) < 20000
    reader.close()


def test_tcp_reader_and_reconnect():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    reader = open_disdrometer(f"tcp://127.0.0.1:{port}")
    conn, _ = srv.accept()
    conn.sendall(format_telegram(T0, 30.0).encode())
    got = []
    for _ in range(50):
        got += reader.poll()
        if got:
            break
        threading.Event().wait(0.02)
    assert got == [(T0, 30.0)]
    conn.close()
    srv.close()
    for _ in range(5):
        reader.poll()  # the server is gone: no crash, disconnected status
    assert not reader.stats.connected
    reader.close()


def test_followed_csv_and_telegram_log(tmp_path):
    csv_path = tmp_path / "d.csv"
    csv_path.write_text("time,rain_rate_mmh\n")
    reader = open_disdrometer(f"csv:{csv_path}")
    assert reader.poll() == []
    with open(csv_path, "a") as f:
        f.write(f"{T0},5.0\n{T0 + 1},bad\n{T0 + 2},7")
    assert reader.poll() == [(T0, 5.0)]  # the last row is not complete yet
    with open(csv_path, "a") as f:
        f.write(".5\n")
    assert reader.poll() == [(T0 + 2, 7.5)]
    assert reader.stats.rejected == 1
    log = tmp_path / "parsivel.log"
    log.write_text("".join(format_telegram(T0 + 10 * i, 5.0 + i) for i in range(3)))
    tr = open_disdrometer(f"telegrams:{log}")
    assert [r for _, r in tr.poll()] == [5.0, 6.0, 7.0]


def test_telegram_log_as_manifest_disdrometer(tmp_path):
    log = tmp_path / "parsivel.log"
    log.write_text("".join(format_telegram(T0 + 10 * i, 5.0 + i) for i in range(4)))
    t, r = read_disdrometer_csv(log)
    np.testing.assert_array_equal(t, T0 + 10 * np.arange(4))
    np.testing.assert_array_equal(r, 5.0 + np.arange(4))
    log.write_text(format_telegram(T0, 5.0) + "01:zz;20:00:00:10;21:04.03.2026;\n")
    with pytest.raises(DataError, match=r"parsivel.log:2: field 01 is 'zz'"):
        read_disdrometer_csv(log)
