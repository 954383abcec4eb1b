"""The live page in a real browser (Debian chromium via Playwright): over a pcap replay it shows
the latest window's prediction as the API gives it, the status line's counters, the trace, the
mixture pdf and the gates, and the scrubber moves back through the ring buffer."""

from __future__ import annotations

import threading
import time

import pytest
from helpers import free_port
from test_browser import browser  # noqa: F401  (the module-scoped chromium fixture)
from test_live_serve import _wait, model_file, pcap_session  # noqa: F401  (fixtures)

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def live_served(pcap_session, model_file):  # noqa: F811
    import uvicorn

    from app.live.service import LiveService, load_live_model
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState

    model, extra, name = load_live_model(str(model_file), None)
    svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=fast", model, extra, model_name=name,
                      learn_s=1.0)
    state = InspectorState(())
    app = create_app(state)
    live_router.attach(app, svc)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    svc.start()
    # The replay is fast and lossless: wait until every frame is processed, so the page's
    # last window is a fixed target.
    assert _wait(lambda: svc.source.stats.ended and svc.runner.frames_done >= 95)
    yield {"url": f"http://127.0.0.1:{port}", "svc": svc, "cutoff": state.cutoff}
    svc.stop()
    server.should_exit = True
    thread.join(timeout=10)


def test_live_page_follows_the_stream(browser, live_served):  # noqa: F811
    import json
    import urllib.request

    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    try:
        page.goto(live_served["url"] + "/live")
        # Following live, the page shows the newest window's prediction, as the API computes it.
        with urllib.request.urlopen(live_served["url"] + "/api/live/step") as r:
            last = json.load(r)
        # (a window at or above the shared cutoff shows "uncertain", not a number)
        certain = last["posterior"]["error_prob"] < live_served["cutoff"]
        want = f"{last['posterior']['prediction_mmh']:.1f}" if certain else "uncertain"
        page.wait_for_function(f"document.getElementById('prediction').textContent === '{want}'", timeout=30_000)
        err = float(page.text_content("#error-prob"))
        assert abs(err - last["posterior"]["error_prob"]) < 0.01
        # The status line carries the counters the issue names.
        page.wait_for_function("document.getElementById('status-line').textContent.includes('fps')", timeout=15_000)
        status = page.text_content("#status-line")
        for word in ("latency", "lost", "reordered", "dropped frames", "buffer"):
            assert word in status, status
        # Trace, pdf and gates are drawn with data.
        for plot in ("trace-plot", "pdf-plot", "gates-plot"):
            page.wait_for_function(f"(document.getElementById('{plot}').data || []).length > 0", timeout=15_000)
        n_pdf = page.evaluate("document.getElementById('pdf-plot').data[0].x.length")
        assert n_pdf == len(last["posterior"]["grid_mmh"])
        # Scrubbing back: untick "follow live", move the slider to the first window; the
        # prediction shown becomes that window's.
        page.uncheck("#follow")
        page.eval_on_selector("#scrub", "el => { el.value = 0; el.dispatchEvent(new Event('input')); }")
        with urllib.request.urlopen(live_served["url"] + "/api/live/trace?since=-1") as r:
            steps = [s for s in json.load(r)["steps"] if "posterior" in s]
        first = (f"{steps[0]['posterior']['prediction_mmh']:.1f}"
                 if steps[0]["posterior"]["error_prob"] < live_served["cutoff"] else "uncertain")
        if first != want:  # only meaningful when the two windows differ in the shown digits
            page.wait_for_function(f"document.getElementById('prediction').textContent === '{first}'",
                                   timeout=15_000)
        assert not errors, errors
        assert all(u.startswith(live_served["url"]) for u in requests), "the page loaded something from elsewhere"
    finally:
        page.close()


def test_live_page_shows_a_dead_thread(browser, pcap_session, model_file):  # noqa: F811
    """A worker thread that died: the page lists it in red with the cause, as the status does."""
    import uvicorn

    from app.live.service import LiveService, load_live_model
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState

    model, extra, name = load_live_model(str(model_file), None)
    svc = LiveService(f"pcap:{pcap_session.recordings[0].bag}?rate=realtime", model, extra, model_name=name)

    def dying_take():
        raise MemoryError("out of memory")

    svc.runner._take = dying_take
    app = live_router.attach(create_app(InspectorState(())), svc)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    svc.start()
    page = browser.new_page()
    try:
        assert _wait(lambda: server.started)
        page.goto(f"http://127.0.0.1:{port}/live")
        page.wait_for_selector("#problems.failed", timeout=15_000)
        text = page.text_content("#problems")
        assert "processing frames stopped (MemoryError: out of memory)" in text and "restart" in text
    finally:
        page.close()
        svc.stop()
        server.should_exit = True
        thread.join(timeout=10)
