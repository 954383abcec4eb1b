"""The live facility mode end to end, as the README runs it: ``rainfall demo --live`` and
``rainfall serve --live pcap:...`` as subprocesses with the 3D view on; the ``/live`` page in
headless chromium shows a prediction, and the viser view sends the stream's points."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from helpers import free_port, get_json, start_cli, stop_cli, wait_json
from test_browser import browser  # noqa: F401  (the module-scoped chromium fixture)
from test_live_serve import model_file, pcap_session  # noqa: F401  (fixtures)
from viser_probe import ViserTestClient

pytestmark = [pytest.mark.browser, pytest.mark.slow]

#: A small VLP-32C preset for the demo (the demo's own is a VLS-128 session of 7,600 frames):
#: two 40 s segments with a disdrometer reading every 0.5 s leave 10 s training windows.
DEMO_PRESET = """
[simulation]
name = "e2e-demo"
sensor = "vlp32c"
scene = "hall"
seed = 3
start_time_s = 1772582400.0
transition_s = 0.0
gap_s = 0.0
[sensor]
return_mode = "dual"
[disdrometer]
interval_s = 0.5
[output]
raw_cloud = "none"
noise_topic = true
validation_s = 1.0
[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [10.0, 30.0]
segment_duration_s = 40.0
"""


def _follow(proc, port: int, viser_port: int, browser, timeout_s: float) -> dict:  # noqa: F811
    """Wait for the service, then check the 3D view's points and the page's prediction."""
    deadline = time.monotonic() + timeout_s
    wait_json(proc, f"http://127.0.0.1:{port}/api/live/status", timeout_s)
    client = ViserTestClient(viser_port)
    try:
        client.send_camera()
        cloud = client.wait_for_points(timeout_s=max(deadline - time.monotonic(), 1.0), min_points=2)
        assert cloud["updates"]["points"].size > 3
    finally:
        client.close()
    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"http://127.0.0.1:{port}/live")
        # A number where the model stands behind the window, else "uncertain" with the 5-95 % range
        # (a model trained on this tiny session is often unsure at the stream's rates).
        page.wait_for_function("/^([0-9]+\\.[0-9]|uncertain)$/.test(document.getElementById('prediction').textContent)",
                               timeout=max(1000 * (deadline - time.monotonic()), 1000))
        shown = page.evaluate("""() => ['prediction', 'error-prob', 'window-range']
                                   .map(id => document.getElementById(id).textContent)""")
        cutoff = get_json(f"http://127.0.0.1:{port}/api/cutoff")["cutoff"]
        if shown[0] == "uncertain":
            assert float(shown[1]) >= cutoff - 0.005, shown
            assert re.fullmatch(r"5–95 %: [\d.]+ – [\d.]+ mm/h", shown[2]), shown
        else:
            assert 0.0 <= float(shown[0]) <= 400.0 and float(shown[1]) <= cutoff + 0.005, shown
            assert re.fullmatch(r"[\d.]+ – [\d.]+ mm/h", shown[2]), shown
        assert re.search(r"\d+\.\d fps", page.text_content("#status-line"))
        assert not errors, errors
    finally:
        page.close()
    return get_json(f"http://127.0.0.1:{port}/api/live/status")


def _stop(proc) -> str:
    return stop_cli(proc, exit_code=130)  # SIGTERM is an interrupt: one line, exit 130


def demo_live(browser, tmp_path: Path, preset_text: str, timeout_s: float) -> dict:  # noqa: F811
    """``rainfall demo --live --preset`` (free ports, its own cache) followed in the page and the
    3D view (:func:`_follow`); returns the last live status."""
    preset = tmp_path / "demo.toml"
    preset.write_text(preset_text)
    port, viser_port, udp = free_port(), free_port(), free_port()
    proc = start_cli(["demo", "--live", "--preset", str(preset), "--cache-dir", str(tmp_path / "c"),
                      "--port", str(port), "--viser-port", str(viser_port), "--udp-port", str(udp)])
    try:
        st = _follow(proc, port, viser_port, browser, timeout_s=timeout_s)
        assert st["healthy"] and st["frames"] > 0 and st["source"]["rejected_packets"] == 0, st
        assert st["disdrometer"]["readings"] > 0, st  # the simulated Parsivel's telegrams
        return st
    finally:
        if proc.poll() is None:
            _stop(proc)


def test_demo_live_as_the_readme_runs_it(browser, tmp_path):  # noqa: F811
    """``rainfall demo --live``: the simulated sensor streams packets over loopback and the page and
    the 3D view follow it (a small preset and free ports; the rest as the README has it)."""
    demo_live(browser, tmp_path, DEMO_PRESET, timeout_s=240)


def test_serve_live_pcap_as_the_readme_runs_it(browser, pcap_session, model_file):  # noqa: F811
    """``rainfall serve --live "pcap:FILE?rate=fast" --model M``: replayed to its end, the page shows
    the last window's prediction and the 3D view the points."""
    port, viser_port = free_port(), free_port()
    pcap = pcap_session.recordings[0].bag
    proc = start_cli(["serve", "--live", f"pcap:{pcap}", "--model", str(model_file), "--port", str(port),
                      "--viser-port", str(viser_port)])
    try:
        st = _follow(proc, port, viser_port, browser, timeout_s=90)
        assert st["healthy"] and st["frames"] > 0 and st["error"] is None, st
    finally:
        if proc.poll() is None:
            _stop(proc)
