"""Every module imports, and ``rainfall serve --live`` starts as the README shows it: a merge that
removes a name one module imports from another breaks an entry point that no other test runs
(``serve --live`` on 1e8986e ended with an ImportError from ``app.live.viewer``)."""

from __future__ import annotations

import importlib
import pkgutil
import time

import pytest
from helpers import free_port, get_json, start_cli, stop_cli, wait_json
from test_live_serve import model_file, pcap_session  # noqa: F401  (fixtures)
from viser_probe import ViserTestClient


def _modules(package: str) -> list[str]:
    root = importlib.import_module(package)
    return sorted(m.name for m in pkgutil.walk_packages(root.__path__, package + "."))


@pytest.mark.parametrize("name", _modules("rainfall_core") + _modules("app"))
def test_every_module_imports(name: str) -> None:
    importlib.import_module(name)


@pytest.mark.slow
def test_serve_live_pcap_shows_points_in_the_3d_view_and_estimates(pcap_session, model_file):  # noqa: F811
    """``rainfall serve --live pcap:FILE --model M`` as a user runs it: the live viser view sends
    the stream's noise points and ``/api/live/status`` reports processed frames and estimates."""
    port, viser_port = free_port(), free_port()
    pcap = pcap_session.recordings[0].bag
    proc = start_cli(["serve", "--live", f"pcap:{pcap}?rate=realtime", "--model", str(model_file), "--port", str(port),
                      "--viser-port", str(viser_port), "--exit-after", "40"])
    try:
        deadline = time.monotonic() + 60
        wait_json(proc, f"http://127.0.0.1:{port}/api/live/status", 60)
        client = ViserTestClient(viser_port)
        try:
            client.send_camera()
            cloud = client.wait_for_points(timeout_s=40, min_points=2)
            assert cloud["updates"]["points"].size > 3
        finally:
            client.close()
        step = None
        while step is None and time.monotonic() < deadline:
            try:
                step = get_json(f"http://127.0.0.1:{port}/api/live/step")
            except OSError:  # 404 until the first window is complete
                time.sleep(0.3)
        assert step is not None and "posterior" in step, "no window estimated"
        assert step["posterior"]["prediction_mmh"] >= 0.0
        status = get_json(f"http://127.0.0.1:{port}/api/live/status")
        assert status["frames"] > 0 and status["error"] is None, status
    finally:
        stop_cli(proc)
