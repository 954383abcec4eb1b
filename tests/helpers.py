"""The helpers the tests (and the benchmarks) share: free loopback ports, the ``rainfall`` command
as a server subprocess, HTTP JSON requests and waiting for a condition.

Plain standard library, no project imports, so a benchmark can use it too
(``sys.path.insert(0, "tests")``; ``from helpers import free_port``). Servers are on 127.0.0.1.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 (TCP; ``socket.SOCK_DGRAM``: UDP) that was free a moment ago."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    return free_port(socket.SOCK_DGRAM)


def get_json(url: str, timeout_s: float = 30.0) -> Any:
    """GET ``url`` and decode its JSON body (an HTTP error status raises ``urllib.error.HTTPError``)."""
    with urllib.request.urlopen(url, timeout=timeout_s) as r:
        return json.load(r)


def post_json(url: str, body: Any, timeout_s: float = 30.0) -> Any:
    """POST ``body`` as JSON to ``url`` and decode the JSON answer."""
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout_s) as r:
        return json.load(r)


def wait_until(predicate: Callable[[], T | None], timeout_s: float, what: str = "the condition",
               every_s: float = 0.2) -> T:
    """Ask ``predicate`` until it returns something true (returned); AssertionError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not come within {timeout_s:g} s")
        time.sleep(every_s)


def wait_job(client: Any, path: str, timeout_s: float = 60.0) -> dict:
    """GET ``path`` on ``client`` (a FastAPI ``TestClient``) until the job there is done or failed."""
    def finished() -> dict | None:
        job = client.get(path).json()
        return job if job["status"] in ("done", "failed") else None

    return wait_until(finished, timeout_s, f"the end of {path}", every_s=0.05)


def start_cli(argv: Sequence[str]) -> subprocess.Popen:
    """``python -m app.cli ARGV`` as a subprocess (stdout and stderr piped, text)."""
    return subprocess.Popen([sys.executable, "-m", "app.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_port(proc: subprocess.Popen, port: int, timeout_s: float = 90.0) -> None:
    """Wait until something listens on 127.0.0.1:``port``; the process ending first fails with its stderr."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"port {port} never opened")


def wait_json(proc: subprocess.Popen, url: str, timeout_s: float) -> Any:
    """The first JSON answer of ``url`` while ``proc`` (the server) runs; fails with its stderr if it ends."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            return get_json(url, timeout_s=5.0)
        except OSError:
            time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    raise AssertionError(f"{url} never answered")


def stop_cli(proc: subprocess.Popen, *, exit_code: int | None = None) -> str:
    """Stop a :func:`start_cli` process (SIGTERM) and return its stderr; no traceback allowed,
    and ``exit_code`` when given (130: SIGTERM stops a service as an interrupt)."""
    if proc.poll() is None:
        proc.terminate()
    _, err = proc.communicate(timeout=60)
    assert "Traceback" not in err, err[-3000:]
    if exit_code is not None:
        assert proc.returncode == exit_code, err[-3000:]
    return err
