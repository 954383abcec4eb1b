"""Per-client playback in the viser view: each browser its own time and colouring, a presenter the
others follow, colour by any field with a fixed range, accumulation, the compare layout."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers import free_port
from viser_probe import ViserTestClient

from app.state import InspectorState
from app.viewer import InspectorViewer
from app.viewer.colouring import colour_bar_figure, colour_values, field_values
from app.viewer.scene import xyz


@pytest.fixture(scope="module")
def state(trained_state) -> InspectorState:
    return trained_state


@pytest.fixture(scope="module")
def two(state):
    """The viewer (per-client playback) and two connected clients with their views."""
    viewer = InspectorViewer(state, port=free_port())
    clients, views = [], []
    for k in range(2):
        c = ViserTestClient(viewer.port)
        c.send_camera()
        views = viewer.wait_for_view(k + 1)
        clients.append(c)
    for v in views:
        assert v.wait_ready(120)
    yield viewer, clients, views
    for c in clients:
        c.close()
    viewer.stop()


def _noise_points(m: dict) -> bool:
    return m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == "/noise" and "points" in m["updates"]


def _wait(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def _quiet(client: ViserTestClient, settle_s: float = 0.5, timeout_s: float = 20.0) -> bool:
    """Wait until ``client`` has received nothing for ``settle_s``."""
    deadline = time.monotonic() + timeout_s
    seen, since = client.count(), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = client.count()
        if now != seen:
            seen, since = now, time.monotonic()
        elif time.monotonic() - since >= settle_s:
            return True
    return False


def test_each_client_has_its_own_playback(two) -> None:
    viewer, (a, b), (va, vb) = two
    assert va.client_id != vb.client_id and viewer.presenter_id is None
    va.set_playing(False)
    vb.set_playing(False)
    for c in (a, b):  # what the views drew before (their first frame) may still be on its way
        assert _quiet(c)
    before_b = vb.index
    start_a, start_b = a.count(), b.count()
    va.step(15)
    assert va.index != before_b and vb.index == before_b
    msg = a.wait_for(_noise_points, start=start_a)
    np.testing.assert_allclose(np.asarray(msg["updates"]["points"], np.float32).reshape(-1, 3),
                               xyz(va.frames[va.index].points), atol=1e-5)
    time.sleep(0.5)
    with b._lock:  # the other browser got none of it
        assert not any(_noise_points(m) for m in b.messages[start_b:])


def test_the_views_share_what_they_draw_alike(two) -> None:
    """Two browsers on one recording: one decoded-frame cache (the second opened no bag), the same
    panel figures at the same moment (built once), one colour bar per range."""
    _, _, (va, vb) = two
    assert va.frames is vb.frames
    for v in (va, vb):
        v.set_playing(False)
    t = float(va.frames.t_s[len(va.frames) // 2])
    va.seek(t)
    vb.seek(t)
    assert va.index == vb.index and va.window_index is not None
    assert va.trace_plot.figure is vb.trace_plot.figure and va.mixture_plot.figure is vb.mixture_plot.figure
    assert va.gates_plot.figure is vb.gates_plot.figure
    assert colour_bar_figure(va.colouring, 0.0, 12.0) is colour_bar_figure(vb.colouring, 0.0, 12.0)


def test_the_others_follow_a_presenter_until_released(two) -> None:
    viewer, _, (va, vb) = two
    viewer.set_presenter(va.client_id)
    try:
        assert va.presenter_checkbox.value and not vb.presenter_checkbox.value
        va.step(7)
        assert _wait(lambda: vb.index == va.index and vb.following == va.client_id
                     and "following the presenter" in vb.status_md.content)
        assert vb.play_button.disabled and vb.time_slider.disabled
    finally:
        viewer.set_presenter(None)
    assert vb.following is None and not vb.play_button.disabled
    held = vb.index
    va.step(3)
    time.sleep(0.3)
    assert vb.index == held


def test_colour_by_range_with_a_fixed_range_and_accumulation(two) -> None:
    _, (a, _), (va, _) = two
    va.set_playing(False)
    i = max(va.index, 5)
    va.step(i - va.index)
    start = a.count()
    va.set_colouring(field="range", colour_map="viridis", range_mode="fixed", lo=0.0, hi=8.0, accumulate=5)
    try:
        expect = np.concatenate([va.frames[j].points for j in range(i - 4, i + 1)])
        msg = a.wait_for(lambda m: m.get("name") == "/noise" and "colors" in m.get("updates", {})
                         and len(m["updates"]["colors"]) == 3 * len(expect), start=start)
        colours = np.asarray(msg["updates"]["colors"], np.uint8).reshape(-1, 3)
        np.testing.assert_array_equal(colours, colour_values(field_values(expect, "range"), 0.0, 8.0, "viridis"))
        assert va.colour_range == (0.0, 8.0)
        assert va.colour_bar.figure.layout.title.text == "range (m) · fixed"
        assert va.colour_field.value == "range" and va.accumulate_slider.value == 5
    finally:
        va.set_colouring(field="intensity", colour_map="paper", range_mode="scan", accumulate=1)


def test_compare_puts_two_rain_rates_side_by_side(two) -> None:
    _, (a, _), (va, _) = two
    start = a.count()
    va.set_compare(["stationary-5", "stationary-50"])
    try:
        def cloud(k):
            return a.wait_for(lambda m: m.get("type") == "PointCloudMessage"
                              and m.get("name") == f"/compare/{k}/points", start=start)

        low, high = (np.asarray(cloud(k)["props"]["points"], np.float32).reshape(-1, 3) for k in (0, 1))
        assert len(high) > 2 * len(low) > 0  # 50 mm/h makes far more rain points than 5 mm/h
        assert low[:, 1].min() > high[:, 1].max()  # slot 0 left of slot 1 on screen (+y is left)
        labels = [m["props"]["text"] for m in a.messages[start:] if m.get("type") == "LabelMessage"]
        assert any("stationary-5 · 5 mm/h" in t for t in labels) and any("50 mm/h" in t for t in labels)
        assert not va.noise_points.visible
    finally:
        va.set_compare([])
    assert va.noise_points.visible and va.compare_layout.slots == ()


def test_a_closed_browser_releases_its_view(state) -> None:
    viewer = InspectorViewer(state, port=free_port())
    try:
        c = ViserTestClient(viewer.port)
        c.send_camera()
        (view,) = viewer.wait_for_view(1)
        c.close()
        assert _wait(lambda: not viewer.views and view.stopped and not view._thread.is_alive())
    finally:
        viewer.stop()


def test_a_view_is_open_from_its_first_frame(state) -> None:
    """A click on the page (and Foxglove) must find the view its browser already sees: from its
    first frame on, the view is the primary one and a page target."""
    viewer = InspectorViewer(state, port=free_port())
    seen: list[tuple[bool, bool]] = []
    viewer.on_view_moved.append(lambda v: seen.append((viewer.primary is v, v in viewer.page_targets())))
    try:
        c = ViserTestClient(viewer.port)
        c.send_camera()
        c.wait_for_points(timeout_s=60, min_points=0)
        assert _wait(lambda: bool(seen)) and seen[0] == (True, True)
        assert viewer.wait_ready(120)  # its timeline drawn before its browser goes
        c.close()
    finally:
        viewer.stop()


def test_the_api_reads_and_moves_the_views_linked_to_the_page(two, state) -> None:
    from fastapi.testclient import TestClient

    from app.server import create_app

    viewer, _, (va, vb) = two
    client = TestClient(create_app(state, viewer=viewer))
    body = client.get("/api/view").json()
    assert {v["client_id"] for v in body["views"]} == {va.client_id, vb.client_id}
    target = float(va.frames.t_s[40])
    moved = client.post("/api/view", json={"t_s": target, "colouring": {"field": "height"}}).json()
    assert abs(va.current_time_s() - target) < 1e-6 and abs(vb.current_time_s() - target) < 1e-6  # both linked
    assert moved["primary"]["colouring"]["field"] == "height" and vb.colouring.field == "height"
    vb.linked_checkbox.value = False  # b unlinks: only a moves
    held = vb.current_time_s()
    client.post("/api/view", json={"t_s": float(va.frames.t_s[60])})
    assert abs(va.current_time_s() - float(va.frames.t_s[60])) < 1e-6 and vb.current_time_s() == held
    vb.linked_checkbox.value = True
    r = client.post("/api/view", json={"colouring": {"field": "colour"}})
    assert r.status_code == 422 and "colour field must be one of" in r.json()["detail"]
    r = client.post("/api/view", json={"recording": "nope"})
    assert r.status_code == 404 and "stationary" in r.json()["detail"]
    for v in (va, vb):
        v.set_colouring(field="intensity")
    assert TestClient(create_app(state)).get("/api/view").status_code == 404
