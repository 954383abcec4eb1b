"""The viser viewer over the simulated session: what a connected client receives (point cloud of a
frame, panel updates as playback moves), crop box changes, disconnects, colours and panels."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import numpy as np
import pytest
from helpers import free_port
from viser_probe import ViserTestClient

from app.state import InspectorState
from app.viewer import InspectorViewer
from app.viewer.panels import gates_figure, tree_layout
from app.viewer.scene import box_edges, intensity_colors, xyz
from rainfall_core.model import ModelConfig


@pytest.fixture(scope="module")
def state(trained_state) -> InspectorState:
    return trained_state


@pytest.fixture(scope="module")
def viewer(state: InspectorState) -> Iterator[InspectorViewer]:
    v = InspectorViewer(state, port=free_port(), per_client=False)
    assert v.wait_ready(120)
    yield v
    v.stop()


@pytest.fixture()
def client(viewer: InspectorViewer) -> Iterator[ViserTestClient]:
    c = ViserTestClient(viewer.port)
    yield c
    c.close()


def _frame_in_next_window(viewer: InspectorViewer) -> int:
    """Index of a later frame whose complete window differs from the current one (with points)."""
    tl = viewer.timeline
    now = tl.window_at(float(viewer.frames[viewer.index].t_s))
    for i in range(viewer.index + 1, len(viewer.frames)):
        w = tl.window_at(float(viewer.frames[i].t_s))
        if w is not None and w != now and len(viewer.frames[i].points):
            return i
    raise AssertionError("the simulated recording is too short for two windows")


def _noise_update(m: dict) -> bool:
    return m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == "/noise" and "points" in m["updates"]


def test_client_receives_the_point_cloud_of_a_frame(viewer: InspectorViewer, client: ViserTestClient) -> None:
    viewer.set_playing(False)
    client.wait_for(lambda m: m.get("type") == "PointCloudMessage" and m.get("name") == "/noise")
    target = _frame_in_next_window(viewer)
    start = client.count()
    viewer.step(target - viewer.index)
    msg = client.wait_for(_noise_update, start=start)
    received = np.asarray(msg["updates"]["points"], dtype=np.float32).reshape(-1, 3)
    np.testing.assert_allclose(received, xyz(viewer.frames[target].points), atol=1e-5)
    msg = client.wait_for(lambda m: m.get("name") == "/noise" and "colors" in m.get("updates", {}), start=start)
    colors = np.asarray(msg["updates"]["colors"], dtype=np.uint8).reshape(-1, 3)
    np.testing.assert_array_equal(colors, intensity_colors(viewer.frames[target].points["intensity"]))


def test_panels_update_when_playback_moves(viewer: InspectorViewer, client: ViserTestClient,
                                           state: InspectorState) -> None:
    viewer.set_playing(False)
    gates_uuid = viewer.gates_plot._impl.uuid
    trace_uuid = viewer.trace_plot._impl.uuid
    target = _frame_in_next_window(viewer)
    updates_before = viewer.panel_updates
    start = client.count()
    viewer.step(target - viewer.index)
    assert viewer.panel_updates > updates_before
    w = viewer.window_index
    expect = viewer.timeline.gate_probs[w]
    t_rel = float(viewer.frames[target].t_s) - float(viewer.frames[0].t_s)

    def plot(m: dict, uuid: str) -> dict | None:
        if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid and "_plotly_json_str" in m["updates"]:
            return json.loads(m["updates"]["_plotly_json_str"])
        return None

    def gates_of_this_window(m: dict) -> bool:
        fig = plot(m, gates_uuid)
        markers = [t for t in fig["data"] if t.get("mode") == "markers+text"] if fig else []
        return bool(markers) and np.allclose(markers[0]["marker"]["color"], expect, atol=1e-9)

    # Messages of earlier updates may still be on their way: wait for the one of this window.
    fig = json.loads(client.wait_for(gates_of_this_window, start=start)["updates"]["_plotly_json_str"])
    labels = [a["text"] for a in fig["layout"]["annotations"]]
    for h in state.model().thresholds:
        assert f"h={h:g}" in labels
    def cursor_x(fig: dict) -> float | None:
        """The trace's time cursor: its one vertical line (the other shapes shade whole windows)."""
        lines = [s for s in fig["layout"]["shapes"] if s.get("type") == "line" and s["x0"] == s["x1"]]
        return lines[-1]["x0"] if lines else None

    trace = client.wait_for(lambda m: (f := plot(m, trace_uuid)) is not None
                            and cursor_x(f) == pytest.approx(t_rel), start=start)
    assert trace is not None
    pred = viewer.timeline.prediction_mmh[w]
    assert f"{pred:.1f} mm/h" in viewer.prediction_md.content


def test_playback_advances_and_survives_a_client_disconnecting(viewer: InspectorViewer,
                                                               client: ViserTestClient) -> None:
    viewer.step(-viewer.index)
    view = viewer.primary  # the speed is the view's (setting it on the viewer set a stray attribute)
    assert view is not None
    view.speed = 8.0
    viewer.set_playing(True)
    try:
        other = ViserTestClient(viewer.port)
        other.wait_for(lambda m: m.get("type") == "PointCloudMessage")
        other.close()  # gone mid-playback
        start = client.count()
        first = viewer.index
        client.wait_for(_noise_update, start=start)
        deadline = time.monotonic() + 10
        while viewer.index == first and time.monotonic() < deadline:
            time.sleep(0.05)
        assert viewer.index != first
        later = client.count()
        client.wait_for(_noise_update, start=later)  # still streaming to the remaining client
        assert viewer._thread.is_alive()
    finally:
        viewer.set_playing(False)
        view.speed = 1.0


def test_crop_box_change_reruns_the_features_on_screen(viewer: InspectorViewer, client: ViserTestClient) -> None:
    viewer.set_playing(False)
    original = viewer.settings.crop_size_m
    start = client.count()
    try:
        # 8 m like the session API test: the pipeline's frame-table cache serves the second one.
        viewer.set_settings(crop_size_m=8.0)
        assert viewer.timeline.settings.crop_size_m == 8.0
        for f in viewer.frames:
            if len(f.points):
                assert np.abs(f.points["x"]).max() <= 4.0 + 1e-6 and np.abs(f.points["y"]).max() <= 4.0 + 1e-6
        msg = client.wait_for(lambda m: m.get("name") == "/crop_box" and "points" in m.get("updates", {}), start=start)
        assert np.abs(np.asarray(msg["updates"]["points"])).reshape(-1, 3)[:, :2].max() == pytest.approx(4.0)
    finally:
        viewer.set_settings(crop_size_m=original)
    assert viewer.timeline.settings.crop_size_m == original


def test_activating_another_model_refreshes_the_timeline(viewer: InspectorViewer, state: InspectorState) -> None:
    first = state.active_model_id
    assert first is not None
    other = state.train(ModelConfig(depth=1), state.default_settings(), activate=True)
    try:
        assert viewer.timeline.model_id == other.id
        assert viewer.timeline.gate_probs.shape[1] == 1
    finally:
        state.activate(first)
    assert viewer.timeline.model_id == first


def test_intensity_colours_run_from_red_to_purple_per_scan() -> None:
    c = intensity_colors(np.array([5.0, 10.0, 15.0]))
    assert tuple(c[0]) == (255, 0, 0)
    r, g, b = (int(v) for v in c[-1])
    assert b == 255 and r > 100 and g == 0  # purple
    np.testing.assert_array_equal(intensity_colors(np.array([3.0, 4.0])), intensity_colors(np.array([30.0, 40.0])))
    assert intensity_colors(np.array([7.0, 7.0])).tolist() == [[255, 0, 0], [255, 0, 0]]


def test_crop_box_edges_and_tree_layout() -> None:
    e = box_edges(10.0, -1.0, 4.0)
    assert e.shape == (12, 2, 3)
    assert np.abs(e[..., :2]).max() == 5.0 and e[..., 2].min() == -1.0 and e[..., 2].max() == 4.0
    lengths = np.linalg.norm(e[:, 1] - e[:, 0], axis=1)
    assert sorted(lengths.round(6).tolist()) == [5.0] * 4 + [10.0] * 8
    gates, experts, gate_parent, expert_parent = tree_layout(2)
    assert gates[0, 0] == pytest.approx(1.5) and gate_parent.tolist() == [-1, 0, 0]
    assert expert_parent.tolist() == [1, 1, 2, 2] and experts[:, 0].tolist() == [0, 1, 2, 3]


def test_gates_figure_before_the_first_window(viewer: InspectorViewer) -> None:
    fig = gates_figure(viewer.timeline, None, (20.0, 10.0, 40.0))
    assert "waiting" in fig.layout.annotations[0].text


def test_a_noise_mode_that_cannot_run_keeps_the_view(viewer: InspectorViewer) -> None:
    from rainfall_core.errors import RainfallError

    before = (viewer.settings, viewer.index, len(viewer.frames))
    with pytest.raises(RainfallError):
        viewer.set_settings(noise="map")  # the simulated session has no map
    assert (viewer.settings, viewer.index, len(viewer.frames)) == before
    assert "could not switch" in viewer.status_md.content and "map" in viewer.status_md.content
    assert viewer.noise_dropdown.value == before[0].noise


def _wait(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_viewer_state_is_released_on_disconnect(viewer: InspectorViewer) -> None:
    released = viewer.released
    viewers = [ViserTestClient(viewer.port) for _ in range(3)]
    for c in viewers:
        c.wait_for(lambda m: m.get("type") == "PointCloudMessage")
        c.send_camera()  # viser counts a client as connected from its first camera pose
    assert _wait(lambda: len(viewer.clients) == 3 and len(viewer.server.get_clients()) == 3)
    viewer._static_cache[("probe", 0)] = (np.zeros((10, 3)), np.zeros((10, 3), np.uint8))
    viewers[0].close()
    assert _wait(lambda: len(viewer.clients) == 2)
    assert ("probe", 0) in viewer._static_cache  # others still watch: the shared cache stays
    for c in viewers[1:]:
        c.close()
    assert _wait(lambda: not viewer.clients and viewer.released == released + 3)
    assert _wait(lambda: not viewer._static_cache)  # the last one gone: released
    assert viewer._thread.is_alive()


def test_the_vehicle_is_drawn_only_when_the_manifest_declares_it(viewer: InspectorViewer,
                                                                  state: InspectorState) -> None:
    from dataclasses import replace

    declared = state.session(viewer.session_id).vehicle
    assert declared is not None and viewer.vehicle is not None  # the simulator declares its car
    assert tuple(viewer.vehicle.dimensions) == pytest.approx(declared.dimensions_m)
    bare = InspectorState([replace(state.session(viewer.session_id), vehicle=None)])
    v = InspectorViewer(bare, port=free_port(), per_client=False)
    try:
        assert v.vehicle is None
        assert v.wait_ready(120)
    finally:
        v.stop()
        bare.close()


def test_the_mixture_panel_draws_the_models_own_pdf(viewer: InspectorViewer, state: InspectorState) -> None:
    viewer.set_playing(False)
    viewer.step(_frame_in_next_window(viewer) - viewer.index)
    tl, w = viewer.timeline, viewer.window_index
    fig = viewer.mixture_plot.figure
    mixture = next(t for t in fig.data if t.name == "mixture")
    x, y = np.asarray(mixture.x, float), np.asarray(mixture.y, float)
    post = state.model(tl.model_id).model.posterior(tl.X[w:w + 1])
    np.testing.assert_allclose(y, np.asarray(post.pdf(x), float)[0], rtol=1e-9, atol=1e-12)
    assert tl.prediction_mmh[w] in x  # the prediction line meets the curve at a computed point
    for m in np.flatnonzero(post.expert_weights[0] > 1e-4):
        assert np.abs(x - post.expert_means[0, m]).min() <= 0.25 * post.expert_stds[0, m] + 1e-9
