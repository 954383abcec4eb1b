"""Loopback soak of the live facility mode with faults injected along the way.

A full dual-return VLS-128 stream in real time (``bench_live.py``'s replay sender, 18,000
packets/s) goes to a ``LiveService`` with a Parsivel2 over TCP (a converter emulated here:
one telegram a second) and ``--record`` onto a small disk (a tmpfs of ``--disk-mb``, as root)
that fills up during the run. Faults, at fixed minutes of the run:

* garbage telegrams (binary noise, an endless line, a year-0 date, 31 February, a number with an
  underscore) at 2 and 3 min;
* garbage packets with valid headers (every block id, return mode and product id right, body,
  azimuths and timestamps random) at 4 and 20 min, ``--garbage`` packets each time;
* the disk fills up (when it does: the recording stops, the estimate goes on);
* the TCP disdrometer drops its connection at 10 and 25 min and listens again 30 s later.

At the end: frames and windows per minute (estimating to the end), every fault in the status,
the recording read back (a valid session of every frame written before the disk filled, built
into windows by the feature pipeline), latency and memory. Run it under the heavy-job lock::

    flock /tmp/rainfall-heavy.lock python3 benchmarks/soak_live.py --model MODEL-live.rfm --minutes 30
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_live import free_port, rss_mb, serve_live  # noqa: E402  (free_port: tests/helpers.py)


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


class Parsivel:
    """A serial-to-Ethernet converter with a Parsivel2 behind it: a TCP server sending one
    telegram a second to whoever connects; ``drop(s)`` closes the connection and stops listening."""

    def __init__(self) -> None:
        self.port = free_port()
        self._stop = threading.Event()
        self._down_until = 0.0
        self._extra: list[bytes] = []
        self._lock = threading.Lock()
        self.sent = 0
        self.connections = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def inject(self, data: bytes) -> None:
        with self._lock:
            self._extra.append(data)

    def drop(self, seconds: float) -> None:
        self._down_until = time.monotonic() + seconds

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        from rainfall_core.io.parsivel import format_telegram
        while not self._stop.is_set():
            if time.monotonic() < self._down_until:
                time.sleep(0.2)
                continue
            srv = socket.socket()
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(("127.0.0.1", self.port))
            srv.listen(1)
            srv.settimeout(0.5)
            conn = None
            while conn is None and not self._stop.is_set():
                try:
                    conn, _ = srv.accept()
                except TimeoutError:
                    continue
            srv.close()
            if conn is None:
                return
            self.connections += 1
            try:
                while not self._stop.is_set() and time.monotonic() >= self._down_until:
                    t = time.time()
                    rate = 20.0 + 15.0 * np.sin(t / 60.0)
                    conn.sendall(format_telegram(t, float(rate)).encode())
                    self.sent += 1
                    with self._lock:
                        extra, self._extra = self._extra, []
                    for e in extra:
                        conn.sendall(e)
                    time.sleep(1.0)
            except OSError:
                pass
            finally:
                conn.close()


def garbage_packets(n: int, port: int) -> None:
    """``n`` packets with valid headers and random bodies to the stream's port."""
    from rainfall_core.io.velodyne import BANK_IDS, PACKET_BYTES, PACKET_DTYPE
    rng = np.random.default_rng(int(time.time()))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for k in range(n):
        pk = np.frombuffer(rng.integers(0, 256, PACKET_BYTES, dtype=np.uint8).tobytes(), PACKET_DTYPE).copy()
        pk["blocks"]["bank"] = np.repeat(np.array(BANK_IDS, np.uint16), 2).tolist() + list(BANK_IDS)
        pk["return_mode"], pk["product_id"] = 0x39, 0xA1
        if k % 2:  # azimuths that pass inside the packet: only the stream check can tell
            pk["blocks"]["azimuth"] = rng.integers(0, 36000)
        sock.sendto(pk.tobytes(), ("127.0.0.1", port))
        if k % 10 == 0:  # paced: a burst faster than the receiver would overflow the socket buffer
            time.sleep(0.002)
    sock.close()


GARBAGE_TELEGRAMS = [b"\x00\xff\xfe binary noise on the line\r\n", b"x" * 20000 + b"\r\n",
                     b"01:0012.345;02:0003.21;20:21:01:01;21:01.01.0000;\r\n",
                     b"01:0012.345;20:21:01:01;21:31.02.2026;\r\n", b"01:1_000;\r\n"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--disk-mb", type=int, default=512,
                    help="size of the tmpfs recorded onto (default 512 MB: full after some 8 minutes)")
    ap.add_argument("--garbage", type=int, default=3000, help="garbage packets per burst")
    ap.add_argument("--disk", default="/mnt/rainfall-soak", help="where the tmpfs is mounted")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="multiply the faults' minutes (a short trial of the script: 0.05)")
    args = ap.parse_args()
    from app.live.service import LiveService, load_live_model

    disk = Path(args.disk)
    disk.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={args.disk_mb}m", "tmpfs", str(disk)], check=True)
    run_s = 60.0 * args.minutes
    parsivel = Parsivel()
    udp, pos, http = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM), free_port()
    model, extra, name = load_live_model(args.model, None)
    svc = LiveService(f"velodyne://127.0.0.1:{udp}?model=VLS-128&calibration=simulator&position_port={pos}", model,
                      extra, model_name=name, disdrometer=f"tcp://127.0.0.1:{parsivel.port}",
                      record_dir=str(disk / "rec"))
    server = serve_live(svc, http)
    sender = subprocess.Popen([sys.executable, str(HERE / "bench_live.py"), "--child-sender", str(udp), str(pos),
                               str(run_s + 60)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    drop_s = 30.0 * min(1.0, 10 * args.time_scale)

    def inject(telegrams) -> None:
        for g in telegrams:
            parsivel.inject(g)

    faults = [(2.0, "garbage telegrams", lambda: inject(GARBAGE_TELEGRAMS[:2])),
              (3.0, "a year-0, a 31 February and an underscore telegram", lambda: inject(GARBAGE_TELEGRAMS[2:])),
              (4.0, f"{args.garbage} garbage packets", lambda: garbage_packets(args.garbage, udp)),
              (10.0, "TCP disdrometer drops for 30 s", lambda: parsivel.drop(drop_s)),
              (20.0, f"{args.garbage} garbage packets", lambda: garbage_packets(args.garbage, udp)),
              (25.0, "TCP disdrometer drops for 30 s", lambda: parsivel.drop(drop_s))]
    print(f"soak: {args.minutes:g} min, stream udp {udp}, Parsivel tcp {parsivel.port}, recording on a "
          f"{args.disk_mb} MB tmpfs; load {_load()}", flush=True)
    t0 = time.monotonic()
    lat: list[float] = []  # frame-to-trace latency (s)
    minute_log, rss, since = [], [], -1
    windows_before = 0
    disk_full_at = None
    step = 60.0 * min(1.0, max(args.time_scale, 0.1))
    next_minute = step
    try:
        while (el := time.monotonic() - t0) < run_s:
            while faults and el >= 60.0 * args.time_scale * faults[0][0]:
                at, what, act = faults.pop(0)
                threading.Thread(target=act, daemon=True).start()
                print(f"[{el / 60:5.1f} min] fault: {what}", flush=True)
            with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/live/trace?since={since}&wait_s=2",
                                        timeout=10) as r:
                body = json.loads(r.read())
            got = time.monotonic()
            seqs = {s["seq"] for s in body["steps"]}
            for s in body["steps"]:
                since = s["seq"]
            with svc.runner._lock:
                lat.extend(got - x.received_s for x in svc.runner.steps if x.seq in seqs)
            if sender.poll() is not None:
                raise SystemExit(f"soak: the sender exited early: {sender.communicate()[1][-2000:]!r}")
            if el >= next_minute:
                st = svc.runner.status()
                windows, windows_before = st["windows"] - windows_before, st["windows"]
                if disk_full_at is None and st["recording"]["stopped"]:
                    disk_full_at = el / 60.0
                    print(f"[{el / 60:5.1f} min] the disk filled up: {st['recording']['stopped']}", flush=True)
                minute_log.append((el / 60.0, st["frames"], st["frames_dropped"], st["source"]["rejected_packets"],
                                   st["disdrometer"]["readings"], st["disdrometer"]["rejected"],
                                   st["recording"]["frames"], st["healthy"], st["windows"]))
                rss.append((el / 60.0, rss_mb()))
                print(f"[{el / 60:5.1f} min] frames {st['frames']}, windows {st['windows']} (+{windows}), dropped "
                      f"{st['frames_dropped']} refused {st['source']['rejected_packets']} lost "
                      f"{st['source']['lost_packets']} disdrometer {st['disdrometer']['readings']} readings / "
                      f"{st['disdrometer']['rejected']} refused, connected {st['disdrometer']['connected']}; "
                      f"recorded {st['recording']['frames']}; healthy {st['healthy']}; RSS {rss[-1][1]:.0f} MB; "
                      f"load {_load()}", flush=True)
                next_minute += step
        final = svc.runner.status()
        end_windows = final["windows"] - minute_log[-1][-1] if minute_log else final["windows"]
    finally:
        sender.terminate()
        sender.wait(10)
        server.should_exit = True
        svc.stop()
        parsivel.stop()
    keys = ("frames", "windows", "frames_dropped", "healthy", "error", "faults", "problems", "disdrometer",
            "recording", "threads")
    print("[end] status:", json.dumps({k: final[k] for k in keys}), flush=True)
    print(f"[end] source: {json.dumps(final['source'])}")
    print(f"[end] windows estimated since the last minute's line: {end_windows}; disk filled at "
          f"{disk_full_at if disk_full_at is None else round(disk_full_at, 1)} min")
    lat_ms = np.array(lat) * 1e3
    if len(lat_ms):
        print(f"[end] frame-to-panel latency: median {np.median(lat_ms):.0f} ms, "
              f"p95 {np.percentile(lat_ms, 95):.0f} ms, "
              f"max {lat_ms.max():.0f} ms over {len(lat_ms)} frames")
    r = np.array(rss)
    if len(r) >= 4:
        half = r[len(r) // 2:]
        print(f"[end] RSS MB: {r[0, 1]:.0f} -> {r[-1, 1]:.0f}, slope over the second half "
              f"{np.polyfit(half[:, 0], half[:, 1], 1)[0]:+.2f} MB/min")
    # The recording: a valid session of every frame written before the disk filled.
    from rainfall_core import pipeline
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.bags import iter_clouds
    from rainfall_core.io.session import load_session
    session = load_session(disk / "rec")
    n = sum(1 for _ in iter_clouds(session.recordings[0].bag, session.topics.cloud))
    cfg = DatasetConfig.load(disk / "rec", cache=False)
    table = pipeline.frame_table(session, session.recordings[0].name, cfg, workers=1)
    print(f"[end] recording read back: {n} frames (status said {final['recording']['frames']}), "
          f"{len(session.recordings)} recording, disdrometer rows "
          f"{(disk / 'rec' / 'disdrometer.csv').read_text().count(chr(10)) - 1}; "
          f"frame table of {len(table.t_s)} frames")
    subprocess.run(["umount", str(disk)], check=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
