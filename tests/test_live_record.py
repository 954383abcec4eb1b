"""Recordings survive: a write error or a full disk closes what was written as a valid session and
the estimate goes on; Ctrl-C at any moment ends with one line, exit 130, and nothing written lost."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from helpers import free_port
from test_live_serve import _wait, model_file, pcap_session  # noqa: F401  (fixtures)

from rainfall_core.io.bags import iter_clouds
from rainfall_core.io.session import load_session
from rainfall_core.live.record import RESERVE_NAME, SessionRecorder
from rainfall_core.preprocess import CropBox

T0 = 1772582400.0
DTYPE = np.dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"), ("return_type", "u1")])


class _FillingFile:
    """A file object whose writes fail with ENOSPC once ``budget`` bytes are spent."""

    def __init__(self, f, budget: int) -> None:
        self.f, self.budget = f, budget

    def write(self, b) -> int:
        if self.budget < len(b):
            raise OSError(errno.ENOSPC, "No space left on device")
        self.budget -= len(b)
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)


def _frame(rng, n=3000):
    pts = np.zeros(n, DTYPE)
    pts["x"], pts["y"], pts["z"] = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), 0.5
    return pts


def _read_back(root):
    session = load_session(root)
    return session, [f.t_s for f in iter_clouds(session.recordings[0].bag, "/lidar/points")]


@pytest.mark.parametrize("room", [200_000, 10**9])
def test_write_error_keeps_every_frame_on_disk(tmp_path, room):
    """The bag file's writes fail after ~3 MB. With 1 GB freed by the reserve (a real
    full disk) the failed chunk is written on the retry and no frame is lost; with 200 kB (the disk
    nearly full) the session keeps every frame up to the last chunk on disk. Either way the bag,
    the CSV and the manifest make a session the pipeline reads, and later frames are ignored."""
    rec = SessionRecorder(tmp_path / "rec", box=CropBox(size_m=10), sensor="vls128", frame_rate_hz=10.0)
    assert (tmp_path / "rec" / RESERVE_NAME).stat().st_size > 0
    storage = rec._bag._writer.storage
    filling = _FillingFile(storage.bio, 3_000_000)
    storage.bio = filling
    real_open = open

    def reopen(*a, **kw):  # what salvage() reopens sees the disk as it is now
        f = real_open(*a, **kw)
        return _FillingFile(f, room) if str(a[0]).endswith(".mcap") else f

    rng = np.random.default_rng(0)
    import builtins
    builtins.open, saved = reopen, builtins.open
    try:
        for k in range(120):
            rec.frame(T0 + 0.1 * k, _frame(rng))
            rec.reading(T0 + 0.1 * k, 5.0 + k)
    finally:
        builtins.open = saved
    st = rec.stats()
    assert st["stopped"] and "No space left on device" in st["stopped"] and "estimate goes on" in st["stopped"]
    assert rec.close() == tmp_path / "rec"
    session, times = _read_back(tmp_path / "rec")
    assert len(times) == st["frames"] > 0
    np.testing.assert_allclose(times, T0 + 0.1 * np.arange(len(times)))
    if room > 10**6:
        assert len(times) > 55  # the chunk that failed went to disk on the retry
    assert not (tmp_path / "rec" / RESERVE_NAME).exists()
    assert (tmp_path / "rec" / "disdrometer.csv").read_text().count("\n") >= len(times)


def _mount_tmpfs(path, size_mb: int) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_full_disk_stops_the_recording_not_the_estimate(pcap_session, model_file, tmp_path):  # noqa: F811
    """A real small disk (tmpfs, 24 MiB): the live service records a fast replay until the disk
    is full; the recording stops with a status line, the estimate runs to the end of the
    replay, and the session on the full disk is valid."""
    from app.live.service import LiveService, load_live_model

    disk = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    if not _mount_tmpfs(disk, 24):
        pytest.skip("cannot mount a tmpfs here (not root?)")
    try:
        model, extra, name = load_live_model(str(model_file), None)
        # The full cloud of the replay (a 60 m box) fills 8 MiB of data in a few seconds of stream.
        svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=fast", model, extra, model_name=name,
                          record_dir=str(disk / "rec"), learn_s=1.0)
        svc.recorder.box = CropBox(size_m=60.0, z_min_m=-5.0, z_max_m=10.0)
        svc.source.limit_range(250.0)  # the whole cloud decoded, for the recorder's big box
        filler = disk / "filler"
        with open(filler, "wb") as f:  # leave ~4 MiB beside the 16 MiB reserve
            f.write(b"\0" * (4 * 2**20))
        svc.start()
        try:
            assert _wait(lambda: svc.source.stats.ended and svc.runner.frames_done >= 95)
            st = svc.runner.status()
        finally:
            svc.stop()
        assert st["healthy"] and st["recording"]["stopped"], st["recording"]
        assert "No space left on device" in st["recording"]["stopped"]
        assert any("recording stopped" in p for p in st["problems"])
        assert st["frames"] >= 95 and "recording" not in st["faults"]  # the estimate went on
        session, times = _read_back(disk / "rec")
        assert 0 < len(times) == st["recording"]["frames"] < st["frames"]
        assert session.segments[0].start_s == pytest.approx(times[0])
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


@pytest.mark.slow
def test_ctrl_c_while_recording_keeps_the_session(pcap_session, model_file, tmp_path):  # noqa: F811
    """``rainfall serve --live pcap:... --record DIR`` interrupted with SIGINT while recording:
    exit 130, the one line "interrupted" and no traceback, and every frame recorded is in the
    session."""
    import json
    import urllib.request

    port, viser_port = free_port(), free_port()
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--live", f"pcap:{pcap_session.recordings[0].bag}?rate=realtime",
         "--model", str(model_file), "--record", str(out), "--port", str(port), "--viser-port", str(viser_port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        recorded = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and recorded < 20:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/live/status", timeout=2) as r:
                    recorded = json.load(r)["recording"]["frames"]
            except OSError:
                pass
            time.sleep(0.2)
        assert recorded >= 20, proc.stderr.read() if proc.poll() is not None else "no frames recorded"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "rainfall serve: interrupted", err
    _, times = _read_back(out)
    assert len(times) >= recorded
