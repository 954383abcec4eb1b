"""The parts of a 3D view (issue 21: state, clock, drawing, GUI) and what makes eight views cheap
beside the API (issue 22): one observable state, frames dropped instead of queued, clouds encoded
once for all views, panel JSON made once."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from helpers import free_port

from app.viewer.clock import PlaybackClock
from app.viewer.colouring import Colouring
from app.viewer.drawing import EncodedClouds
from app.viewer.view_state import Change, ViewState


def _state(**kw) -> ViewState:
    return ViewState(recording="r", settings=("s",), **kw)


def test_the_state_tells_its_subscribers_each_change_once() -> None:
    s = _state()
    seen: list[Change] = []
    only_speed: list[Change] = []
    s.connect(seen.append)
    s.connect(only_speed.append, "speed")
    s.index = 3
    s.index = 3  # the same value: no event (a widget set from the state does not loop back)
    s.update(speed=2.0, playing=True)
    s.colouring = Colouring(field="range")
    assert [(c.name, c.old, c.new) for c in seen[:3]] == [("index", 0, 3), ("speed", 1.0, 2.0),
                                                          ("playing", False, True)]
    assert seen[3].new.field == "range"
    assert [c.name for c in only_speed] == ["speed"]
    with pytest.raises(AttributeError, match="no field"):
        s.connect(seen.append, "nonsense")


class _Clock:
    """A clock over 10 Hz frames whose drawing costs ``cost_s`` each."""

    def __init__(self, cost_s: float, busy=lambda: False) -> None:
        self.state = _state()
        self.shown: list[int] = []
        self.t = np.arange(200) * 0.1

        def show(i: int) -> None:
            time.sleep(cost_s)
            self.shown.append(i)
            self.state.index = i

        self.clock = PlaybackClock(self.state, frame_times=lambda: self.t, show=show, busy=busy,
                                   frame_period_s=lambda: 0.1, on_error=lambda e: None, idle=lambda: None,
                                   name="test-clock")


def test_a_view_short_of_time_drops_frames_and_keeps_the_speed() -> None:
    c = _Clock(cost_s=0.25)
    try:
        c.state.update(speed=2.0, playing=True)
        time.sleep(2.0)
        c.state.playing = False
    finally:
        c.clock.stop()
    # 2 s at 2x is ~40 frames of playback; each draw takes 0.25 s, so ~8 were drawn and the rest dropped.
    assert 2 <= len(c.shown) <= 10
    assert c.shown[-1] >= 25  # playback kept its pace: the frames in between were skipped
    assert c.clock.dropped >= 15
    assert all(b > a for a, b in zip(c.shown, c.shown[1:]))


def test_a_view_plays_every_frame_when_it_has_the_time() -> None:
    c = _Clock(cost_s=0.0)
    try:
        c.state.update(playing=True)
        time.sleep(1.2)
        c.state.playing = False
    finally:
        c.clock.stop()
    # ~12 frames due at 1x; 100 ms a frame is ample even on a busy machine: none (or hardly any) dropped.
    assert len(c.shown) >= 6 and c.clock.dropped <= 2
    assert c.shown[0] == 1 and c.shown[-1] == len(c.shown) + c.clock.dropped


def test_no_frame_is_pushed_while_the_client_has_not_taken_the_last_one() -> None:
    busy = threading.Event()
    busy.set()
    c = _Clock(cost_s=0.0, busy=busy.is_set)
    try:
        c.state.update(speed=4.0, playing=True)
        time.sleep(0.5)
        assert c.shown == []
        busy.clear()
        time.sleep(0.5)
    finally:
        c.clock.stop()
    assert c.shown and c.shown[0] > 5  # the first frame after the wait is the one due then


def test_a_cloud_is_encoded_once_for_the_views_showing_it() -> None:
    clouds = EncodedClouds(max_entries=4)
    pts = np.zeros(5, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    pts["x"] = np.arange(5)
    pts["intensity"] = np.arange(5) * 10
    calls = []

    def make():
        calls.append(1)
        return pts

    a = clouds.get(("rec", "s", 7, 1), make, Colouring())
    b = clouds.get(("rec", "s", 7, 1), make, Colouring())
    assert a is b and len(calls) == 1 and clouds.shared == 1
    assert a[3] == 5 and a[2] == (0.0, 40.0)
    np.testing.assert_array_equal(a[0][:, 0], np.arange(5))
    assert not a[0].flags.writeable  # shared: nobody may change it
    other = clouds.get(("rec", "s", 7, 1), make, Colouring(field="range"))
    assert other is not a and len(calls) == 2
    empty = clouds.get(("rec", "s", 8, 1), lambda: pts[:0], Colouring())
    assert empty[3] == 0 and empty[0].shape == (1, 3)


def test_a_panel_figure_is_serialised_once_for_every_handle() -> None:
    import json

    import viser

    from app.viewer import panels
    from app.viewer.controls import set_figure

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        config = {"displayModeBar": False}
        a = server.gui.add_plotly(panels.empty_figure("A", "x"), config=config)
        b = server.gui.add_plotly(panels.empty_figure("A", "x"), config=config)
        fig = panels.empty_figure("Gates", "waiting")
        assert panels.empty_figure("Gates", "waiting") is fig  # made once
        set_figure(a, fig)
        set_figure(b, fig)
        assert a.figure is fig and b.figure is fig
        assert a._plotly_json_str is b._plotly_json_str  # one serialisation for both handles
        sent = json.loads(a._plotly_json_str)
        assert sent["config"]["displayModeBar"] is False
        assert sent["layout"]["annotations"][0]["text"] == "waiting"
    finally:
        server.stop()
