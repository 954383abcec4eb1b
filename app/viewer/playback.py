"""One playback of the session in the 3D view: :class:`PlaybackView`.

Per-client playback (the default of :class:`app.viewer.InspectorViewer`): every browser that
connects gets its own view: its own recording, time, speed, crop box, colouring and compare
layout, drawn with viser's client-scoped GUI and scene nodes, so two engineers can look at two
moments at once. A view whose *Presenter* box is ticked is followed by the others (recording,
settings and time; see ``InspectorViewer.set_presenter``).

What a view shows (sensor frame, x forward, y left, z up; camera top-down):

- the current frame's rain noise points inside the crop box, coloured by the chosen field
  (:mod:`app.viewer.colouring`; default the paper's Fig. 2: intensity, per scan, red to purple),
  optionally the last N frames accumulated; a colour bar says what the colours mean;
- optionally the raw cloud of the frame, dimmed grey (the static scene);
- the crop box as a wireframe;
- or, in the compare layout (:mod:`app.viewer.compare`), chosen segments side by side;
- side panels, in step with playback: the prediction with its +- window and error probability,
  the gate probabilities laid out as the tree, the mixture pdf with each expert's weighted
  Gaussian (on a grid dense around every expert: the curve is the model's own numbers), and the
  disdrometer trace with the predicted rain, its 5-95 % band and a cursor at the current time.

Playback: play/pause, speed, a time slider, single-frame steps and *follow live* (real-time 1x
playback that keeps the newest frame on screen and starts over at the end of the recording).
Changing the crop box size or the noise extraction re-runs the features of the recording on
screen (the state caches them).

A view is four parts: its state (:class:`app.viewer.view_state.ViewState`: what it shows, one
observable object), its GUI (:class:`app.viewer.controls.ViewControls`: the side panel's layout,
callbacks and plots), its playback clock (:class:`app.viewer.clock.PlaybackClock`: moves the
frame forward in time, dropping frames it cannot show in time) and its scene drawing
(:class:`app.viewer.drawing.SceneDrawing`). This class ties them to the data: the frames and the
timeline of the recording on screen, the model's panels, the presenter.

Frames are decoded on demand (:class:`app.viewer.frames.LazyFrames`), and the timeline is built on
a background thread after the service's start-up (:mod:`app.startup`) is done; until then the
status line and a progress bar show how far it is.

All scene and GUI updates of a view go through its lock, so its playback clock, GUI callbacks
and the state's model-change notifications never interleave half an update.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from app.progress import WorkProgress, following
from app.state import DatasetSettings, InspectorState, pdf_grid, support_of
from app.viewer import panels
from app.viewer.clock import PlaybackClock
from app.viewer.colouring import Colouring, available_fields
from app.viewer.compare import COMPARE_FRAMES, NONE, NOW, Slot, compare_options
from app.viewer.controls import PANEL_MIN_INTERVAL_S, ViewControls
from app.viewer.drawing import SceneDrawing
from app.viewer.frames import LazyFrames
from app.viewer.scene import box_edges
from app.viewer.view_state import ViewState
from rainfall_core.errors import RainfallError
from rainfall_core.model.pdf_grid import adaptive_grid
from rainfall_core.timeline import RecordingTimeline


def available_fields_of(session: Any) -> tuple[str, ...]:
    """The colour fields of the session's clouds (from the first frame of its first recording;
    intensity first, the paper's default)."""
    from rainfall_core.dataset import resolver_for
    from rainfall_core.io.bags import read_cloud_at
    from rainfall_core.pipeline import frame_times_ns

    try:
        rec = session.recordings[0]
        cfg = resolver_for(session).defaults  # the session's [features], parsed once for the state and views
        times = frame_times_ns(session, rec, cfg)
        topic = session.topics.noise or session.topics.cloud
        fields = available_fields(read_cloud_at(rec.bag, topic, int(times[0])).points) if len(times) else ()
    except (RainfallError, OSError, IndexError):
        fields = ()
    return fields or ("intensity", "range", "height")


class _StateField:
    """A read-only attribute of a view that is a field of its :class:`ViewState` (one copy: the state's)."""

    def __init__(self, field: str) -> None:
        self.field = field

    def __get__(self, view: Any, owner: type | None = None) -> Any:
        if view is None:
            return self
        return getattr(view.view_state, self.field)

    def __set__(self, view: Any, value: Any) -> None:  # read only, as a property without a setter
        raise AttributeError(f"'PlaybackView' attribute '{self.field}' is read only: use the view's commands")


class PlaybackView:
    """One playback of the session: its state, GUI (playback, view, colour, compare and model
    panels), playback clock and scene, shown through ``target``.

    ``target`` is a viser client (per-client playback: only that browser sees it) or the server
    (one view everyone shares). Thread-safe: every scene and GUI update holds the view's lock.
    The GUI handles (``status_md``, ``play_button``, ...) and scene nodes (``noise_points``,
    ``exclusion_boxes``, ...) are reachable as attributes of the view.

    Args:
        viewer: the :class:`app.viewer.InspectorViewer` it belongs to (state, start-up, caches).
        target: ``viser.ClientHandle`` or ``viser.ViserServer``.
        client_id: the client's id (None for the shared view).
        recording: the recording to start with (default: the first one).
        start_playing: start playback at once.
        on_created: called with the view once its GUI and scene exist, before it loads and draws
            its first frame (the viewer registers it there: a seek from the page that comes while
            the browser receives its first frame must reach the view).
    """

    def __init__(self, viewer: Any, target: Any, *, client_id: int | None = None, recording: str | None = None,
                 start_playing: bool = False, on_created: Callable[[PlaybackView], None] | None = None) -> None:
        self.viewer = viewer
        self.target = target
        self.client_id = client_id
        self.state: InspectorState = viewer.state
        self.startup = viewer.startup
        self.session_id = viewer.session_id
        session = self.state.session(self.session_id)
        #: What the view shows: the GUI, the clock and the scene observe it.
        self.view_state = ViewState(recording=recording or session.recordings[0].name,
                                    settings=self.state.default_settings(self.session_id), playing=start_playing)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.colour_range: tuple[float, float] = (0.0, 1.0)
        self.window_index: int | None = None
        self.panel_updates = 0
        self._panel_pending = False
        self._status_s = 0.0
        self._static_cache = viewer._static_cache  # shared by the views: the raw clouds do not differ
        self._first_load = True
        self.frames: LazyFrames | list = []
        self._frame_t = np.zeros(0)
        self._t0 = 0.0
        self._n_points = 0
        self.gate_note = ""
        self._build_note = ""
        self.timeline: RecordingTimeline | None = None
        #: Set once the timeline of the recording on screen is loaded (or failed to).
        self.ready = threading.Event()
        #: Set once the view is made (its first frame drawn, its clock running).
        self.made = threading.Event()
        self._load_generation = 0
        #: A time sought (unix s) before the frames were there, applied when they come.
        self._pending_seek_s: float | None = None
        self.drawing = SceneDrawing(target, self.view_state, viewer.encoded_clouds, client_id=client_id,
                                    crop_edges=self._box_points())
        self.gui = ViewControls(self, target.gui, self.view_state, session=session,
                                colour_fields=viewer.colour_fields, presenter=client_id is not None)
        if on_created is not None:
            on_created(self)
        self._load_recording(background=True)
        self.clock = PlaybackClock(
            self.view_state, frame_times=lambda: self._frame_t, show=self._clock_shows, busy=self.drawing.busy,
            frame_period_s=lambda: 1.0 / self.state.session(self.session_id).frame_rate_hz,
            on_error=self._playback_failed, idle=self._idle,
            name=f"rainfall-playback-{'shared' if client_id is None else client_id}")
        self.made.set()

    def __getattr__(self, name: str) -> Any:
        # The GUI handles and scene nodes (view.status_md, view.noise_points, ...) of its two parts.
        if not name.startswith("__"):
            for part in ("gui", "drawing"):
                owner = self.__dict__.get(part)
                if owner is not None and name in owner.__dict__:
                    return owner.__dict__[name]
        raise AttributeError(f"'PlaybackView' object has no attribute '{name}'")

    # ---- the state, as the view's attributes ----------------------------------------------------

    # The state's fields the view's callers read as its attributes (read only: changes go through
    # the view's commands, which keep the GUI, the clock and the scene in step).
    recording: str = _StateField("recording")  # type: ignore[assignment]
    settings: DatasetSettings = _StateField("settings")  # type: ignore[assignment]
    index: int = _StateField("index")  # type: ignore[assignment]
    follow_live: bool = _StateField("follow_live")  # type: ignore[assignment]
    show_static: bool = _StateField("show_static")  # type: ignore[assignment]
    colouring: Colouring = _StateField("colouring")  # type: ignore[assignment]
    #: Set while this view follows a presenter (its own playback controls are off).
    following: int | None = _StateField("following")  # type: ignore[assignment]

    @property
    def playing(self) -> bool:
        return self.view_state.playing

    @playing.setter
    def playing(self, playing: bool) -> None:
        self.set_playing(playing)

    @property
    def speed(self) -> float:
        return self.view_state.speed

    @speed.setter
    def speed(self, speed: float) -> None:
        self.set_speed(speed)

    @property
    def compare_slots(self) -> list[str]:
        return list(self.view_state.compare_slots)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    @property
    def t0(self) -> float:
        """Time of the recording's first frame (unix s)."""
        return self._t0

    @property
    def _thread(self) -> threading.Thread:
        return self.clock.thread

    # ---- data -------------------------------------------------------------------------------

    def _box_points(self) -> np.ndarray:
        box = self.state.dataset_config(self.settings).box  # the z range of the session's [features]
        return box_edges(box.size_m, box.z_min_m, box.z_max_m)

    def _draw_exclusions(self) -> None:
        """The exclusion boxes of the dataset on screen (red wireframes) and the status line's note."""
        gate = self.state.dataset_config(self.settings).gate
        self.drawing.show_exclusions(tuple(gate.exclusions))
        self.gate_note = ("" if not gate.active else
                          " · excluded: " + ", ".join(f"box {k + 1}" for k in range(len(gate.exclusions)))
                          + ("" if gate.intensity_range is None else
                             f" · intensity {gate.intensity_range[0]:g}..{gate.intensity_range[1]:g}"))

    def _load_recording(self, *, background: bool = False) -> None:
        """(Re)load the frames (lazily) and the timeline of the current recording and settings.

        ``background``: build a timeline that is not in memory yet on a thread (after the
        service's start-up) and return at once; the panels follow when it is there."""
        with self._lock:
            self._load_generation += 1
            generation = self._load_generation
            self.gui.busy.visible = True
            self.status_md.content = f"reading **{self.recording}** (crop {self.settings.crop_size_m:g} m, " \
                                     f"noise {self.settings.noise})…"
            try:
                self.frames = self.viewer.frames_of(self.recording, self.settings)
                self._set_frame_times(self.frames.t_s)
                if self._pending_seek_s is not None and len(self.frames):
                    self.view_state.index = self._nearest_frame(self._pending_seek_s)
                    self._first_load, self._pending_seek_s = False, None
                self._static_cache.clear()
                self.drawing.show_crop_box(self._box_points())
                self._draw_exclusions()
                self.ready.clear()
                later = background and (self._starting()
                                        or not self.state.timeline_ready(self.settings, self.recording))
                if later:
                    self.timeline = None
                    self._refresh_model_cache()
                    self._show_frame(min(self.index, max(0, len(self.frames) - 1)), force_panels=True)
                else:
                    self._install_timeline(self.state.timeline(self.settings, self.recording))
            finally:
                if not background:
                    self.gui.show_progress(None)
        if later:
            threading.Thread(target=self._load_timeline_later, args=(generation,), name="rainfall-view-load",
                             daemon=True).start()

    def _set_frame_times(self, t_s: np.ndarray) -> None:
        self._frame_t = t_s
        self._t0 = float(t_s[0]) if len(t_s) else 0.0
        self.gui.set_time_span(float(t_s[-1] - self._t0) if len(t_s) > 1 else 1.0)

    def _starting(self) -> bool:
        return self.startup is not None and not self.startup.done.is_set()

    def _install_timeline(self, timeline: RecordingTimeline) -> None:
        """Show ``timeline`` (caller holds the lock): frame times, model, panels."""
        self.timeline = timeline
        if self.stopped:  # its browser is gone: nothing to draw on
            self.ready.set()
            return
        if isinstance(self.frames, LazyFrames):
            self.frames.set_times(timeline.frame_t_s)
            self._set_frame_times(self.frames.t_s)
        self._refresh_model_cache()
        index = self.index
        if self._first_load:
            index = self._first_useful_frame()
            self._first_load = False
        self._show_frame(min(index, max(0, len(self.frames) - 1)), force_panels=True)
        self.ready.set()

    def _load_timeline_later(self, generation: int) -> None:
        """Wait for the service's start-up (showing its progress), then build and show the
        timeline, with the build's progress (frames read, time left, or queued) in the status
        line and the progress bar."""
        settings, recording = self.settings, self.recording
        try:
            while self._starting() and not self.stopped:
                with self._lock:
                    self.gui.show_progress(float(self.startup.progress))
                    self._show_status()
                self.startup.wait(1.0)

            def show(p: WorkProgress) -> None:
                with self._lock:
                    if generation == self._load_generation and not self.stopped:
                        self.gui.show_progress(p.fraction)
                        self._build_note = p.text()
                        self._show_status()

            with following(lambda: self.state.build_progress(settings, recording), show):
                timeline = self.state.timeline(settings, recording)  # outside the lock: may take long
            with self._lock:
                if generation == self._load_generation:
                    self._build_note = ""
                    self._install_timeline(timeline)
        except Exception as exc:  # noqa: BLE001 - the view keeps running and says why
            with self._lock:
                self._build_note = ""
                self.status_md.content = f"**could not build the timeline:** {exc}"
            self.ready.set()
        finally:
            with self._lock:
                if generation == self._load_generation and not self.stopped:
                    self.gui.show_progress(None)

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        """Block until the timeline of the recording on screen is shown (True) or ``timeout_s``."""
        return self.ready.wait(timeout_s)

    def _first_useful_frame(self) -> int:
        """Where playback starts: the end of the first window with ground truth, so that the
        panels have something to show at once (recordings often start in a transition)."""
        tl = self.timeline
        if tl is None:
            return 0
        ok = np.flatnonzero(np.isfinite(tl.target_mmh))
        if not len(ok) or not len(self._frame_t):
            return 0
        return int(np.clip(np.searchsorted(self._frame_t, tl.window_end_s[ok[0]]), 0, len(self._frame_t) - 1))

    def _refresh_model_cache(self) -> None:
        entry = self.state.model() if self.state.active_model_id else None
        self._thresholds = entry.thresholds if entry else ()
        if entry is not None:
            self._grid = pdf_grid(entry.model)
            self._support = support_of(entry.model)
        else:
            self._support = support_of(None)
            self._grid = np.linspace(*self._support, 10)

    def _reload_timeline(self) -> None:
        with self._lock:
            if self.timeline is None:  # the background load installs it
                return
            settings, recording, generation = self.settings, self.recording, self._load_generation
        timeline = self.state.timeline(settings, recording)  # outside the lock: playback goes on
        with self._lock:
            if generation == self._load_generation:
                self.timeline = timeline
                self._refresh_model_cache()
                self._show_frame(self.index, force_panels=True)

    def set_recording(self, name: str, *, wait: bool = True) -> None:
        """Show another recording of the session (from its start); ``wait``: return once its
        timeline is shown (else it builds in the background, with its progress on screen)."""
        self.state.recording(self.session_id, name)
        with self._lock:
            if name == self.recording:
                return
            self._switch(recording=name, settings=self.settings, index=0)
        if wait:
            self.ready.wait()

    def set_settings(self, *, crop_size_m: float | None = None, noise: str | None = None, wait: bool = True) -> None:
        """Change the crop box size and/or the noise extraction; re-runs the features on screen.

        The frames at the new settings show at once; the timeline (features of every window, the
        model's estimates) builds in the background with its progress in the status line and the
        progress bar. ``wait``: return only once it is shown (the GUI's widgets do not wait)."""
        with self._lock:
            new = self.settings.with_overrides(crop_size_m=None if crop_size_m is None else float(crop_size_m),
                                               noise=noise)
            if new == self.settings:
                return
            self.state.set_view_settings(new)  # checked there (the session's resolver), before the view switches
            self._switch(recording=self.recording, settings=new, index=self.index)
        if wait:
            self.ready.wait()

    def adopt_model_gate(self) -> bool:
        """Take the exclusion boxes and intensity range of the active model's dataset (e.g. a
        training request's override) into the settings on screen, so that the boxes drawn and the
        points shown are the ones the model's features were built with. True if the view switched."""
        mid = self.state.active_model_id
        if mid is None:
            return False
        model_settings = self.state.model(mid).settings
        if model_settings.session_id != self.session_id:
            return False
        with self._lock:
            new = replace(self.settings, exclude_boxes=model_settings.exclude_boxes,
                          intensity_min=model_settings.intensity_min, intensity_max=model_settings.intensity_max)
            if new == self.settings:
                return False
            try:
                self._switch(recording=self.recording, settings=new, index=self.index)
            except RainfallError:
                return False  # _switch said why in the status line and kept what was shown
        return True

    def on_cutoff_changed(self) -> None:
        """The shared cutoff moved (the page's filter): redraw the panels with it."""
        with self._lock:
            self._panel_pending = True
            if self.timeline is not None:
                self._update_panels()

    def on_active_model_changed(self) -> None:
        """The active model changed: adopt its gate (which reloads everything) or reload the timeline."""
        if not self.adopt_model_gate():
            self._reload_timeline()

    def _switch(self, *, recording: str, settings: DatasetSettings, index: int) -> None:
        """Load another recording or setting; if its features cannot be computed (e.g. ``label``
        noise on a cloud without labels), say why in the status line and keep what was shown."""
        s = self.view_state
        old = (s.recording, s.settings, s.index)
        s.update(recording=recording, settings=settings, index=index)
        try:
            self._load_recording(background=True)
        except RainfallError as exc:
            s.update(recording=old[0], settings=old[1], index=old[2])
            self._load_recording(background=True)
            self.status_md.content = f"**could not switch:** {exc}"
            raise

    # ---- playback ---------------------------------------------------------------------------

    def set_playing(self, playing: bool) -> None:
        with self._lock:
            self.view_state.playing = bool(playing)

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self.view_state.speed = float(speed)

    def set_follow_live(self, follow: bool) -> None:
        with self._lock:
            if follow:
                self.view_state.update(follow_live=True, speed=1.0, playing=True)
            else:
                self.view_state.follow_live = False

    def set_show_static(self, show: bool) -> None:
        with self._lock:
            self.view_state.show_static = bool(show)
            if len(self.frames):
                self._show_frame(self.index, force_panels=False)

    def step(self, n: int) -> None:
        """Move ``n`` frames (negative: back) and update the scene and the panels at once."""
        with self._lock:
            if not self.frames:
                return
            self._first_load = False  # a moment chosen before the timeline is ready is kept when it comes
            self._show_frame(int(np.clip(self.index + n, 0, len(self.frames) - 1)), force_panels=True)

    def seek(self, t_s: float) -> None:
        """Show the frame nearest ``t_s`` (absolute time, s)."""
        with self._lock:
            if not self.frames:
                self._pending_seek_s = float(t_s)  # the view is starting: there once its frames are
                return
            self._first_load = False  # the timeline arriving later must not move the view off this moment
            self._show_frame(self._nearest_frame(t_s), force_panels=True)

    def _nearest_frame(self, t_s: float) -> int:
        i = int(np.clip(np.searchsorted(self._frame_t, t_s), 0, len(self._frame_t) - 1))
        if i > 0 and abs(self._frame_t[i - 1] - t_s) < abs(self._frame_t[i] - t_s):
            i -= 1
        return i

    def _clock_shows(self, i: int) -> None:
        """The playback clock's next frame (under the lock; nothing if playback stopped meanwhile)."""
        with self._lock:
            if self.playing and i < len(self.frames):
                self._show_frame(i, force_panels=False, playing=True)

    def _playback_failed(self, exc: Exception) -> None:
        with self._lock:
            self.status_md.content = f"playback stopped: {type(exc).__name__}: {exc}"
            self.view_state.playing = False

    def _idle(self) -> None:
        if self._panel_pending:
            with self._lock:
                self._update_panels()

    # ---- drawing ----------------------------------------------------------------------------

    def _show_frame(self, i: int, *, force_panels: bool, playing: bool = False) -> None:
        """Draw frame ``i`` (caller holds the lock) and update the panels when its window changed.

        ``playing``: a frame of the playback clock: the status line and the time slider follow
        at most at the panels' rate (each is a message to the browser per frame otherwise)."""
        self.view_state.index = i
        if self.stopped:
            return
        if not self.frames:
            self.status_md.content = f"recording **{self.recording}** has no frames"
            return
        frame = self.frames[i]
        if not self.compare_slots:
            n_acc = self.colouring.accumulate
            frames = self.frames

            def points() -> np.ndarray:  # the last N frames together: one rain frame is sparse
                if n_acc <= 1:
                    return frame.points
                return np.concatenate([frames[j].points for j in range(max(0, i - n_acc + 1), i + 1)])

            n, rng = self.drawing.draw_frame((self.recording, self.settings, i, n_acc), points)
            if n:
                self.colour_range = rng
            if self.show_static:
                self.drawing.draw_static(self._static_cache, (self.recording, i),
                                         lambda: self.state.raw_frame(self.session_id, self.recording,
                                                                      int(frame.bag_time_ns)),
                                         self.state.dataset_config(self.settings).noise)
            self._n_points = n
            self.gui.update_colour_bar(self.colouring, *self.colour_range)
        t = float(frame.t_s)
        now = time.perf_counter()
        if not playing or now - self._status_s >= PANEL_MIN_INTERVAL_S:
            self._status_s = now
            self.gui.show_time(t - self._t0)
            self._show_status()
        self.viewer._view_moved(self)
        w = self.timeline.window_at(t) if self.timeline is not None else None
        if w != self.window_index or force_panels:
            self.window_index = w
            self._panel_pending = True
        if self._panel_pending and self.gui.panels_due(force_panels):
            self._update_panels()

    def _show_status(self) -> None:
        """The status line: recording, frame, time, points, settings; the start-up's progress while it runs."""
        if not len(self.frames) or self.stopped:
            return
        i = self.index
        t = float(self._frame_t[i]) if i < len(self._frame_t) else self._t0
        line = (f"**{self.recording}** · frame {i + 1}/{len(self.frames)} · t = {t - self._t0:.1f} s · "
                f"{self._n_points} noise points · crop {self.settings.crop_size_m:g} m · "
                f"noise {self.settings.noise}{self.gate_note}")
        if self.following is not None:
            line += "  \nfollowing the presenter (untick *Presenter* there, or tick it here, to take over)"
        if self._starting():
            line += f"  \npreparing the model: {self.startup.describe()}"
        elif self.timeline is None:
            line += f"  \nbuilding the timeline of this recording: {self._build_note or '…'}"
        self.status_md.content = line

    def _update_panels(self) -> None:
        """Re-send the prediction text and the three plotly panels for the current window."""
        if self.stopped:
            return
        tl, w = self.timeline, self.window_index
        t = float(self._frame_t[self.index]) if len(self._frame_t) else 0.0
        self._panel_pending = False
        if tl is None:
            self.gui.show_waiting(self.startup.describe() if self._starting()
                                  else f"building the timeline: {self._build_note or '…'}")
            return
        cutoff = self.state.cutoff
        self.gui.model_fix.update(tl)
        # Views at the same window (eight playing the same minutes, a browser that connects)
        # share the gates and mixture figures (tens of ms of CPU each through plotly); the text and
        # the trace's cursor follow each view's own time (the trace's body is shared, see
        # panels.trace_figure), shared too by views at the same moment.
        window = (id(tl), tl.model_id, self.state.active_model_id, w, tuple(self._thresholds), tuple(self._support),
                  cutoff)
        gates, mixture = self.viewer.shared_panels(tl, window, lambda: self._window_panels(tl, w, cutoff))
        markdown, trace = self.viewer.shared_panels(
            tl, ("moment", *window, t),
            lambda: (panels.prediction_markdown(tl, w, t, cutoff=cutoff), panels.trace_figure(tl, w, t, cutoff=cutoff)))
        self.gui.show_panels(markdown, gates, mixture, trace)
        self.panel_updates += 1

    def _window_panels(self, tl: RecordingTimeline, w: int | None, cutoff: float) -> tuple:
        """(gates, mixture) figures of window ``w``, windows at or above ``cutoff`` shown as uncertain."""
        pdfs, grid = None, self._grid
        if w is not None and self.state.active_model_id is not None and tl.model_id is not None and not tl.mismatch:
            post = self.state.model(tl.model_id).model.posterior(tl.X[w:w + 1])
            # Dense around each expert, so the drawn pdf peaks where the model's numbers say.
            grid = adaptive_grid(post.expert_weights[0], post.expert_means[0], post.expert_stds[0], self._support,
                                 view=panels.mixture_view(tl, w, self._support),
                                 marks=(*(tl.posterior[k][w] for k in ("prediction_mmh", "window_lo_mmh",
                                                                       "window_hi_mmh")), tl.target_mmh[w]))
            pdfs = np.asarray(post.component_pdfs(grid), float)[0]
        return (panels.gates_figure(tl, w, self._thresholds),
                panels.mixture_figure(tl, w, grid_mmh=grid, support_mmh=self._support, pdfs=pdfs, cutoff=cutoff))

    # ---- colouring and compare --------------------------------------------------------------

    def set_colouring(self, **changes: Any) -> None:
        """Change how points are coloured (fields of :class:`app.viewer.colouring.Colouring`);
        redraws the frame (and the compare layout)."""
        with self._lock:
            new = replace(self.colouring, **changes)
            if new == self.colouring:
                return
            self.view_state.colouring = new
            if self.compare_slots:
                self._draw_compare()
            elif len(self.frames):
                self._show_frame(self.index, force_panels=False)

    def set_compare(self, slots: list[str]) -> None:
        """Show the chosen slots (segment names or ``current time``; ``none`` skipped) side by side;
        an empty list goes back to playback."""
        session = self.state.session(self.session_id)
        options = compare_options(session)
        chosen = [s for s in slots if s != NONE]
        unknown = [s for s in chosen if s not in options]
        if unknown:
            raise RainfallError(f"compare: unknown slot(s) {', '.join(unknown)} (choose from {', '.join(options)})")
        with self._lock:
            self.view_state.compare_slots = tuple(chosen)
            if chosen:
                self._draw_compare()
            else:
                self.drawing.clear_compare(self.settings.crop_size_m)
                if len(self.frames):
                    self._show_frame(self.index, force_panels=False)

    def _slot(self, name: str) -> Slot:
        """The accumulated frames of one compare slot (caller holds the lock)."""
        n = max(COMPARE_FRAMES, self.colouring.accumulate)
        if name == NOW:
            frames, rec = self.frames, self.recording
            t = float(self._frame_t[self.index]) if len(self._frame_t) else 0.0
            end = self.index
            label = f"t = {t - self._t0:.1f} s"
        else:
            seg = next(s for s in self.state.session(self.session_id).segments
                       if (s.name or f"{s.recording}@{s.start_s:.0f}") == name)
            rec = seg.recording
            if rec == self.recording:  # frames may still be [] (not loaded): an empty slot below
                frames, frame_t = self.frames, self._frame_t
            else:
                other = self._other_frames(rec)
                frames, frame_t = other, other.t_s
            t = 0.5 * (seg.start_s + seg.end_s)
            end = int(np.clip(np.searchsorted(frame_t, t), 0, max(0, len(frames) - 1)))
            rate = f" · {seg.nominal_rate_mmh:g} mm/h" if seg.nominal_rate_mmh is not None else ""
            label = f"{name}{rate}"
        if not len(frames):
            return Slot(label=label, points=np.zeros(0, self._empty_dtype()), recording=rec, t_s=t)
        pts = np.concatenate([frames[j].points for j in range(max(0, end - n + 1), end + 1)])
        return Slot(label=f"{label} · {n} frames", points=pts, recording=rec, t_s=t)

    def _empty_dtype(self):
        return np.dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])

    def _other_frames(self, recording: str) -> LazyFrames:
        cache = self.__dict__.setdefault("_compare_frames", {})
        key = (recording, self.settings)
        if key not in cache:
            cache.clear()  # one other recording at a time: bounded
            cache[key] = self.viewer.frames_of(recording, self.settings)
        return cache[key]

    def _draw_compare(self) -> None:
        """Draw the compare layout (caller holds the lock): one colour range over every slot."""
        slots = [self._slot(name) for name in self.compare_slots]
        self.colour_range = self.drawing.draw_compare(slots, self.state.dataset_config(self.settings).box,
                                                      self.settings.crop_size_m)
        self.gui.update_colour_bar(self.colouring, *self.colour_range)

    # ---- presenter ----------------------------------------------------------------------------

    def follow(self, recording: str, settings: DatasetSettings, index: int, presenter_id: int) -> None:
        """Show what the presenter shows (its recording, settings and frame); own playback stops."""
        with self._lock:
            if self.following != presenter_id:
                self.view_state.update(playing=False, following=presenter_id)
            if recording != self.recording or settings != self.settings:
                self.view_state.update(recording=recording, settings=settings, index=index)
                self._load_recording(background=True)
            if len(self.frames):
                self._show_frame(int(np.clip(index, 0, len(self.frames) - 1)), force_panels=False)

    def unfollow(self) -> None:
        """Back to this view's own playback, from where the presenter was."""
        with self._lock:
            self.view_state.following = None
            self._show_status()

    @property
    def linked_to_page(self) -> bool:
        return bool(self.gui.linked_checkbox.value)

    def _own_controls(self) -> tuple:
        return self.gui.own_controls()

    def set_presenter_box(self, value: bool) -> None:
        self.gui.set_presenter_box(value)

    def position(self) -> tuple[str, DatasetSettings, int]:
        """(recording, settings, frame index) shown now."""
        with self._lock:
            return self.recording, self.settings, self.index

    def current_estimate(self) -> Any:
        """The :class:`app.estimate.Estimate` of the window on screen (None before one is complete
        or while the timeline builds)."""
        from app.estimate import window_estimate

        with self._lock:
            tl, w = self.timeline, self.window_index
            return None if tl is None or w is None else window_estimate(tl, w, self.state.cutoff)

    def build_status(self) -> dict[str, Any] | None:
        """What the view is building now (``{"text", "fraction"}``), or None."""
        with self._lock:
            note = self._build_note
            if self.timeline is not None or not note:
                return None
            return {"text": note, "fraction": round(self.gui.progress, 4)}

    def current_time_s(self) -> float | None:
        """Time (unix s) of the frame on screen (None before frames are there)."""
        with self._lock:
            return float(self._frame_t[self.index]) if self.index < len(self._frame_t) else None

    # ---- shutdown -------------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop this view's playback clock (its GUI and scene nodes go with its client)."""
        self._stop.set()
        clock = self.__dict__.get("clock")  # None while the view is still being made
        if clock is not None:
            clock.stop()
