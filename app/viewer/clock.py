"""The playback clock of one 3D view: :class:`PlaybackClock`, a thread that moves the frame on
screen forward in time while the view's :class:`app.viewer.view_state.ViewState` says *playing*.

Playback is paced by the wall clock, not by the frames drawn: the frame shown is the one at
``start time + elapsed x speed``. When a view gets less CPU than its frame rate needs (a busy host,
eight views beside the API) or its client is slow to take the frames (``busy()``), the frames it
could not show in time are dropped instead of queued, so playback keeps its speed, the view's push
rate falls to what it gets, and the API is not starved by a backlog of clouds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from app.viewer.view_state import ViewState

#: Shortest wait between two looks at the clock, s (also while a client is busy).
MIN_TICK_S = 0.005
#: Wait while not playing (a change of the state wakes the clock at once).
IDLE_TICK_S = 0.2
class PlaybackClock:
    """Moves ``state.index`` through the frames while ``state.playing``.

    Args:
        state: the view's state (``playing``, ``speed``, ``follow_live``, ``index``).
        frame_times: ``() -> (F,) frame times, s`` of the recording on screen (may change).
        show: ``(index) -> None``: draw frame ``index`` (called with the view's lock held by the caller's
            wrapper; exceptions stop playback through ``on_error``).
        busy: ``() -> bool``: the client has not taken the last frame yet (the frame then waits).
        frame_period_s: ``() -> s`` between the last frame and the first when playback wraps around.
        on_error: called with the exception that stopped playback.
        idle: called on each idle tick (not playing): e.g. panels waiting to be re-sent.
        name: the thread's name.
    """

    def __init__(self, state: ViewState, *, frame_times: Callable[[], np.ndarray], show: Callable[[int], None],
                 busy: Callable[[], bool], frame_period_s: Callable[[], float],
                 on_error: Callable[[Exception], None], idle: Callable[[], None], name: str) -> None:
        self.state = state
        self._frame_times = frame_times
        self._show = show
        self._busy = busy
        self._frame_period_s = frame_period_s
        self._on_error = on_error
        self._idle = idle
        self._stop = threading.Event()
        self._wake = threading.Event()
        #: Frames skipped because the view could not show them in time (for the tests and the benchmark).
        self.dropped = 0
        #: (wall time, playback time) the clock counts from; reset by any change of the state.
        self._anchor: tuple[float, float] | None = None
        state.connect(self._restart, "playing", "speed", "follow_live", "index", "recording", "settings")
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    @property
    def thread(self) -> threading.Thread:
        return self._thread

    def _restart(self, _change: object) -> None:
        self._anchor = None
        self.wake()

    def wake(self) -> None:
        self._wake.set()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

    def _speed(self) -> float:
        return 1.0 if self.state.follow_live else float(self.state.speed)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = self._frame_times()
            if not self.state.playing or len(t) < 2:
                self._anchor = None
                self._wake.wait(IDLE_TICK_S)
                self._wake.clear()
                self._idle()
                continue
            wait = self._tick(t)
            self._wake.wait(wait)
            self._wake.clear()

    def _tick(self, t: np.ndarray) -> float:
        """Show the frame due now (if the client can take it); returns the seconds to wait."""
        now = time.perf_counter()
        i = min(int(self.state.index), len(t) - 1)
        if self._anchor is None:  # count from the frame on screen: the next one is due one frame later
            self._anchor = (now, float(t[i]))
        nxt = i + 1
        wrap = nxt >= len(t)
        t_next = float(t[i]) + self._frame_period_s() if wrap else float(t[nxt])
        t_play = self._anchor[1] + (now - self._anchor[0]) * self._speed()
        if t_play < t_next:
            return max(MIN_TICK_S, (t_next - t_play) / self._speed())
        if self._busy():
            return MIN_TICK_S
        if wrap:
            target, t_target = 0, float(t[0])
        else:
            # The newest frame due: the ones between were not shown in time and are dropped.
            target = int(np.clip(np.searchsorted(t, t_play, side="right") - 1, nxt, len(t) - 1))
            t_target = float(t[target])
            self.dropped += target - nxt
        anchor = self._anchor
        try:
            self._show(target)
        except Exception as exc:  # noqa: BLE001 - keep the server alive; the view says what went wrong
            self._on_error(exc)
            return IDLE_TICK_S
        # Showing moved state.index (which reset the anchor): keep counting from where playback is
        # (after a wrap-around, from the first frame).
        self._anchor = (time.perf_counter(), t_target) if wrap else anchor
        return MIN_TICK_S
