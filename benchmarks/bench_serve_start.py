"""Benchmark: how soon `rainfall serve` answers on a cold session (no stored model, no cached
features), and how long the background preparation of features and the default model takes.

Run by hand (not a test)::

    python3 benchmarks/bench_serve_start.py SESSION_DIR [--no-wait]

SESSION_DIR is only read: a scratch session folder beside a fresh feature cache is made in a
temporary folder (manifest and disdrometer log copied, bags linked), so nothing of the real
session or the user's caches is used or changed. Reported, from the spawn of the process:
seconds to the first 200 of the page (``/``), ``/api/config`` and the viser view, and (unless
``--no-wait``) to the start-up being done, the baseline: what the first answer took before the
background start, when serve prepared everything first.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import free_port  # noqa: E402  (the tests' loopback helpers)


def get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
    except OSError:
        return 0, b""


def scratch_session(src: Path, dst: Path) -> None:
    dst.mkdir()
    for item in src.iterdir():
        if item.name == "model.rfm" or item.name.startswith("."):
            continue
        if item.is_dir():
            (dst / item.name).symlink_to(item.resolve(), target_is_directory=True)
        else:
            shutil.copy2(item, dst / item.name)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("session", type=Path)
    ap.add_argument("--no-wait", action="store_true", help="stop once the page and the view answer")
    ap.add_argument("--timeout", type=float, default=1800.0)
    args = ap.parse_args()
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="bench-serve-start-") as tmp:
        session = Path(tmp) / "session"
        scratch_session(args.session, session)
        env = {**os.environ, "LIDAR_RAINFALL_CACHE": str(Path(tmp) / "cache"), "PYTHONPATH": str(repo)}
        port, viser_port = free_port(), free_port()
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", str(session), "--port", str(port),
                                 "--viser-port", str(viser_port)], env=env, cwd=tmp,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        first: dict[str, float] = {}
        urls = {"page": f"http://127.0.0.1:{port}/", "config": f"http://127.0.0.1:{port}/api/config",
                "viser view": f"http://127.0.0.1:{viser_port}/"}
        done_s = None
        try:
            while time.monotonic() - t0 < args.timeout:
                for name, url in urls.items():
                    if name not in first and get(url)[0] == 200:
                        first[name] = time.monotonic() - t0
                if len(first) == len(urls):
                    if args.no_wait:
                        break
                    code, body = get(f"http://127.0.0.1:{port}/api/startup")
                    if code == 200 and json.loads(body)["status"] != "running":
                        done_s = time.monotonic() - t0
                        status = json.loads(body)
                        break
                if proc.poll() is not None:
                    print(proc.communicate()[1], file=sys.stderr)  # it has exited: the rest of its stderr
                    return 1
                time.sleep(0.1)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        for name in urls:
            print(f"first 200 of the {name:<10}: {first.get(name, float('nan')):6.1f} s after the spawn")
        if done_s is not None:
            print(f"start-up {status['status']} (features + default model): {done_s:6.1f} s "
                  f"= the baseline: before the background start, nothing answered before this")
            print(f"ratio first answer / baseline: {max(first.values()) / done_s:.3f}")
        print(f"load average: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
