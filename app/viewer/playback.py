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

Frames are decoded on demand (:class:`app.viewer.frames.LazyFrames`), and the timeline is built on
a background thread after the service's start-up (:mod:`app.startup`) is done; until then the
status line and a progress bar show how far it is.

All scene and GUI updates of a view go through its lock, so its playback thread, GUI callbacks
and the state's model-change notifications never interleave half an update.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
import viser

from app.progress import WorkProgress, following
from app.state import DatasetSettings, InspectorState, pdf_grid, support_of
from app.viewer import panels
from app.viewer.colouring import (
    COLOUR_MAPS,
    MAX_ACCUMULATE,
    Colouring,
    available_fields,
    colour_bar_figure,
    colour_points,
    colour_values,
    field_values,
    value_range,
)
from app.viewer.compare import COMPARE_FRAMES, GAP_M, MAX_COMPARE, NONE, NOW, CompareLayout, Slot, compare_options
from app.viewer.frames import LazyFrames
from app.viewer.model_fix import ModelFixPanel
from app.viewer.scene import box_edges, box_edges_between, xyz
from rainfall_core.errors import RainfallError
from rainfall_core.model.pdf_grid import adaptive_grid
from rainfall_core.settings import CROP_SIZE_M, NOISE_MODES
from rainfall_core.timeline import RecordingTimeline

SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")
#: Most often the plotly panels are re-sent during fast playback (their JSON is ~10-50 kB each).
PANEL_MIN_INTERVAL_S = 0.25
#: Most raw (static) points drawn per frame.
MAX_STATIC_POINTS = 60_000
#: Step of the crop-box slider, m (also its lowest value: the rule is CROP_SIZE_M's, > 0).
CROP_SLIDER_STEP_M = 1.0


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


class PlaybackView:
    """One playback of the session: its GUI (playback, view, colour, compare and model panels),
    its scene nodes (noise points, static points, crop box, compare layout) and its own
    recording, time, speed and settings, shown through ``target``.

    ``target`` is a viser client (per-client playback: only that browser sees it) or the server
    (one view everyone shares). Thread-safe: every scene and GUI update holds the view's lock.

    Args:
        viewer: the :class:`app.viewer.InspectorViewer` it belongs to (state, start-up, caches).
        target: ``viser.ClientHandle`` or ``viser.ViserServer``.
        client_id: the client's id (None for the shared view).
        recording: the recording to start with (default: the first one).
        start_playing: start playback at once.
    """

    def __init__(self, viewer: Any, target: Any, *, client_id: int | None = None, recording: str | None = None,
                 start_playing: bool = False) -> None:
        self.viewer = viewer
        self.target = target
        self.client_id = client_id
        self.state: InspectorState = viewer.state
        self.startup = viewer.startup
        self.session_id = viewer.session_id
        session = self.state.session(self.session_id)
        self.recording = recording or session.recordings[0].name
        self.settings: DatasetSettings = self.state.default_settings(self.session_id)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.index = 0
        self.playing = start_playing
        self.speed = 1.0
        self.follow_live = False
        self.show_static = False
        self.colouring = Colouring()
        self.colour_range: tuple[float, float] = (0.0, 1.0)
        self._bar_key: tuple | None = None
        self.compare_slots: list[str] = []
        #: Set while this view follows a presenter (its own playback controls are off).
        self.following: int | None = None
        self.window_index: int | None = None
        self.panel_updates = 0
        self._last_panel_s = 0.0
        self._panel_pending = False
        self._setting_slider = False
        self._static_cache = viewer._static_cache  # shared by the views: the raw clouds do not differ
        self._first_load = True
        self.frames: LazyFrames | list = []
        self._frame_t = np.zeros(0)
        self._t0 = 0.0
        self.timeline: RecordingTimeline | None = None
        #: Set once the timeline of the recording on screen is loaded (or failed to).
        self.ready = threading.Event()
        self._load_generation = 0
        self._build_scene()
        self._build_gui()
        self._load_recording(background=True)
        self._thread = threading.Thread(target=self._playback_loop, daemon=True,
                                        name=f"rainfall-playback-{'shared' if client_id is None else client_id}")
        self._thread.start()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def _build_scene(self) -> None:
        scene = self.target.scene
        self.crop_box = scene.add_line_segments("/crop_box", self._box_points(), colors=(30, 30, 30),
                                                thickness=2.0, thickness_units="screen")
        self.static_points = scene.add_point_cloud("/static", np.zeros((1, 3), np.float32), colors=(150, 150, 150),
                                                   point_size=0.04, point_shading="flat", visible=False)
        self.noise_points = scene.add_point_cloud("/noise", np.zeros((1, 3), np.float32), colors=(255, 0, 0),
                                                  point_size=0.07, point_shape="circle", point_shading="flat",
                                                  precision="float32")
        self.compare_layout = CompareLayout(scene)
        self.exclusion_boxes = scene.add_line_segments("/exclusions", np.zeros((1, 2, 3), np.float32),
                                                       colors=(200, 30, 30), thickness=2.0, thickness_units="screen",
                                                       visible=False)

    def _draw_exclusions(self) -> None:
        """The exclusion boxes of the dataset on screen (red wireframes; hidden without any)."""
        gate = self.state.dataset_config(self.settings).gate
        if gate.exclusions:
            self.exclusion_boxes.points = np.concatenate([box_edges_between(b.lower, b.upper) for b in gate.exclusions])
        self.exclusion_boxes.visible = bool(gate.exclusions)
        self.gate_note = ("" if not gate.active else
                          " · excluded: " + ", ".join(f"box {k + 1}" for k in range(len(gate.exclusions)))
                          + ("" if gate.intensity_range is None else
                             f" · intensity {gate.intensity_range[0]:g}..{gate.intensity_range[1]:g}"))

    def _box_points(self) -> np.ndarray:
        box = self.state.dataset_config(self.settings).box  # the z range of the session's [features]
        return box_edges(box.size_m, box.z_min_m, box.z_max_m)

    def _build_gui(self) -> None:
        gui = self.target.gui
        session = self.state.session(self.session_id)
        with gui.add_folder("Playback"):
            self.status_md = gui.add_markdown("loading…")
            self.play_button = gui.add_button("Play" if not self.playing else "Pause", icon=viser.Icon.PLAYER_PLAY)
            self.step_buttons = gui.add_button_group("Step", options=("◀ frame", "frame ▶"))
            self.time_slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0)
            self.speed_dropdown = gui.add_dropdown("Speed", options=SPEEDS, initial_value="1")
            self.follow_checkbox = gui.add_checkbox("Follow live", initial_value=False,
                                                    hint="real-time playback showing the newest frame")
            self.linked_checkbox = gui.add_checkbox(
                "Linked to the page", initial_value=True,
                hint="a window clicked in the inspector page's scatter, filter curve or trace moves this view there")
            self.presenter_checkbox = None
            if self.client_id is not None:
                self.presenter_checkbox = gui.add_checkbox(
                    "Presenter", initial_value=False,
                    hint="the other viewers follow this one (recording, time, crop box) until unticked")
        with gui.add_folder("View"):
            self.recording_dropdown = gui.add_dropdown("Recording", options=tuple(r.name for r in session.recordings),
                                                       initial_value=self.recording)
            self.crop_slider = gui.add_slider("Crop box (m)", min=CROP_SLIDER_STEP_M,
                                              max=float(CROP_SIZE_M.maximum or 100.0), step=CROP_SLIDER_STEP_M,
                                              initial_value=float(self.settings.crop_size_m))
            modes = NOISE_MODES if session.map_file is not None else tuple(m for m in NOISE_MODES if m != "map")
            self.noise_dropdown = gui.add_dropdown("Noise extraction", options=modes,
                                                   initial_value=self.settings.noise if self.settings.noise in modes
                                                   else modes[0])
            self.static_checkbox = gui.add_checkbox("Static points (dimmed)", initial_value=False)
            self.point_size_slider = gui.add_slider("Point size (m)", min=0.02, max=0.3, step=0.01, initial_value=0.07)
            self.busy = gui.add_progress_bar(0.0, visible=False, animated=True)
        with gui.add_folder("Colour"):
            fields = self.viewer.colour_fields
            self.colour_field = gui.add_dropdown("Colour by", options=fields, initial_value=fields[0])
            self.colour_map = gui.add_dropdown("Colour map", options=COLOUR_MAPS, initial_value="paper")
            self.colour_range_dropdown = gui.add_dropdown("Range", options=("per scan", "fixed"),
                                                          initial_value="per scan")
            self.colour_lo = gui.add_number("Fixed from", initial_value=0.0, step=0.5, disabled=True)
            self.colour_hi = gui.add_number("Fixed to", initial_value=100.0, step=0.5, disabled=True)
            self.accumulate_slider = gui.add_slider("Accumulate frames", min=1, max=MAX_ACCUMULATE, step=1,
                                                    initial_value=1, hint="draw the last N frames together")
            self.colour_bar = gui.add_plotly(colour_bar_figure(self.colouring, 0.0, 1.0), aspect=0.12,
                                             config={"displayModeBar": False, "staticPlot": True})
        with gui.add_folder("Compare", expand_by_default=False):
            options = compare_options(session)
            self.compare_checkbox = gui.add_checkbox("Side by side", initial_value=False,
                                                     hint="the chosen segments next to each other, from above")
            self.compare_dropdowns = [gui.add_dropdown(f"Slot {k + 1}", options=options,
                                                       initial_value=options[min(k + 1, len(options) - 1)] if k < 2
                                                       else "none")
                                      for k in range(MAX_COMPARE)]
        with gui.add_folder("Model"):
            self.model_fix = ModelFixPanel(self, gui)
            self.prediction_md = gui.add_markdown("")
            config = {"displayModeBar": False, "staticPlot": False}
            # viser 1.1 draws a plotly figure `aspect` x its width high.
            self.gates_plot = gui.add_plotly(panels._empty("Gate probabilities", "…"), aspect=0.8, config=config)
            self.mixture_plot = gui.add_plotly(panels._empty("Mixture pdf", "…"), aspect=0.62, config=config)
            self.trace_plot = gui.add_plotly(panels._empty("Rain rate over time", "…"), aspect=0.75, config=config)

        @self.play_button.on_click
        def _(_: Any) -> None:
            self.set_playing(not self.playing)

        @self.step_buttons.on_click
        def _(event: Any) -> None:
            self.step(-1 if event.target.value.startswith("◀") else 1)

        @self.time_slider.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                self.seek(self._t0 + float(self.time_slider.value))

        @self.speed_dropdown.on_update
        def _(_: Any) -> None:
            self.speed = float(self.speed_dropdown.value)

        @self.follow_checkbox.on_update
        def _(_: Any) -> None:
            self.set_follow_live(bool(self.follow_checkbox.value))

        @self.recording_dropdown.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                with contextlib.suppress(RainfallError):  # reported in the status line
                    self.set_recording(str(self.recording_dropdown.value), wait=False)

        @self.crop_slider.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                with contextlib.suppress(RainfallError):
                    self.set_settings(crop_size_m=float(self.crop_slider.value), wait=False)

        @self.noise_dropdown.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                with contextlib.suppress(RainfallError):
                    self.set_settings(noise=str(self.noise_dropdown.value), wait=False)

        @self.static_checkbox.on_update
        def _(_: Any) -> None:
            with self._lock:
                self.show_static = bool(self.static_checkbox.value)
                self.static_points.visible = self.show_static
                self._show_frame(self.index, force_panels=False)

        @self.point_size_slider.on_update
        def _(_: Any) -> None:
            self.noise_points.point_size = float(self.point_size_slider.value)
            self.compare_layout.point_size = float(self.point_size_slider.value)

        def colouring_changed(_: Any) -> None:
            if self._setting_slider:
                return
            fixed = self.colour_range_dropdown.value == "fixed"
            self.colour_lo.disabled = self.colour_hi.disabled = not fixed
            with contextlib.suppress(ValueError):
                self.set_colouring(field=str(self.colour_field.value), colour_map=str(self.colour_map.value),
                                   range_mode="fixed" if fixed else "scan", lo=float(self.colour_lo.value),
                                   hi=float(self.colour_hi.value), accumulate=int(self.accumulate_slider.value))

        for handle in (self.colour_field, self.colour_map, self.colour_range_dropdown, self.colour_lo,
                       self.colour_hi, self.accumulate_slider):
            handle.on_update(colouring_changed)

        def compare_changed(_: Any) -> None:
            if not self._setting_slider:
                self.set_compare([str(d.value) for d in self.compare_dropdowns] if self.compare_checkbox.value else [])

        for handle in (self.compare_checkbox, *self.compare_dropdowns):
            handle.on_update(compare_changed)

        presenter_checkbox = self.presenter_checkbox
        if presenter_checkbox is not None:
            @presenter_checkbox.on_update
            def _(_: Any) -> None:
                if not self._setting_slider:
                    self.viewer.set_presenter(self.client_id if presenter_checkbox.value else None,
                                              requested_by=self.client_id)

    # ---- data -------------------------------------------------------------------------------

    def _load_recording(self, *, background: bool = False) -> None:
        """(Re)load the frames (lazily) and the timeline of the current recording and settings.

        ``background``: build a timeline that is not in memory yet on a thread (after the
        service's start-up) and return at once; the panels follow when it is there."""
        with self._lock:
            self._load_generation += 1
            generation = self._load_generation
            self.busy.visible = True
            self.status_md.content = f"reading **{self.recording}** (crop {self.settings.crop_size_m:g} m, " \
                                     f"noise {self.settings.noise})…"
            try:
                self.frames = self.viewer.frames_of(self.recording, self.settings)
                self._frame_t = self.frames.t_s
                self._t0 = float(self._frame_t[0]) if len(self._frame_t) else 0.0
                self._set_slider_span()
                self._static_cache.clear()
                self.crop_box.points = self._box_points()
                self._draw_exclusions()
                self.ready.clear()
                later = background and (self._starting()
                                        or not self.state.timeline_ready(self.settings, self.recording))
                if later:
                    self.timeline = None
                    self._refresh_model_cache()
                    self.index = min(self.index, max(0, len(self.frames) - 1))
                    self._show_frame(self.index, force_panels=True)
                else:
                    self._install_timeline(self.state.timeline(self.settings, self.recording))
            finally:
                if not background:
                    self.busy.visible = False
        if later:
            threading.Thread(target=self._load_timeline_later, args=(generation,), name="rainfall-view-load",
                             daemon=True).start()

    def _starting(self) -> bool:
        return self.startup is not None and not self.startup.done.is_set()

    def _set_slider_span(self) -> None:
        span = float(self._frame_t[-1] - self._t0) if len(self._frame_t) > 1 else 1.0
        self._setting_slider = True
        try:
            self.time_slider.max = max(span, 0.1)
        finally:
            self._setting_slider = False

    def _install_timeline(self, timeline: RecordingTimeline) -> None:
        """Show ``timeline`` (caller holds the lock): frame times, model, panels."""
        self.timeline = timeline
        if self.stopped:  # its browser is gone: nothing to draw on
            self.ready.set()
            return
        if isinstance(self.frames, LazyFrames):
            self.frames.set_times(timeline.frame_t_s)
            self._frame_t = self.frames.t_s
            self._t0 = float(self._frame_t[0]) if len(self._frame_t) else 0.0
            self._set_slider_span()
        self._refresh_model_cache()
        if self._first_load:
            self.index = self._first_useful_frame()
            self._first_load = False
        self.index = min(self.index, max(0, len(self.frames) - 1))
        self._show_frame(self.index, force_panels=True)
        self.ready.set()

    def _load_timeline_later(self, generation: int) -> None:
        """Wait for the service's start-up (showing its progress), then build and show the
        timeline, with the build's progress (frames read, time left, or queued) in the status
        line and the progress bar."""
        settings, recording = self.settings, self.recording
        try:
            while self._starting() and not self.stopped:
                with self._lock:
                    self.busy.visible = True
                    self.busy.value = 100.0 * float(self.startup.progress)
                    self._show_status()
                self.startup.wait(1.0)

            def show(p: WorkProgress) -> None:
                with self._lock:
                    if generation == self._load_generation and not self.stopped:
                        self.busy.visible = True
                        self.busy.value = 100.0 * p.fraction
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
                    self.busy.visible = False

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
        old = (self.recording, self.settings, self.index)
        self.recording, self.settings, self.index = recording, settings, index
        try:
            self._load_recording(background=True)
        except RainfallError as exc:
            self.recording, self.settings, self.index = old
            self._load_recording(background=True)
            self._sync_view_widgets()
            self.status_md.content = f"**could not switch:** {exc}"
            raise

    def _sync_view_widgets(self) -> None:
        """Put the View folder's widgets back to the settings shown (without re-triggering them)."""
        self._setting_slider = True
        try:
            self.recording_dropdown.value = self.recording
            self.crop_slider.value = float(self.settings.crop_size_m)
            self.noise_dropdown.value = self.settings.noise
        finally:
            self._setting_slider = False

    # ---- playback ---------------------------------------------------------------------------

    def set_playing(self, playing: bool) -> None:
        with self._lock:
            self.playing = playing
            self.play_button.label = "Pause" if playing else "Play"
            self.play_button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
        self._wake.set()

    def set_follow_live(self, follow: bool) -> None:
        with self._lock:
            self.follow_live = follow
            self.speed_dropdown.disabled = follow
            self.time_slider.disabled = follow
            if follow:
                self.speed = 1.0
                self.speed_dropdown.value = "1"
                self.set_playing(True)
        self._wake.set()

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
                return
            i = int(np.clip(np.searchsorted(self._frame_t, t_s), 0, len(self.frames) - 1))
            if i > 0 and abs(self._frame_t[i - 1] - t_s) < abs(self._frame_t[i] - t_s):
                i -= 1
            self._first_load = False  # the timeline arriving later must not move the view off this moment
            self._show_frame(i, force_panels=True)

    def _playback_loop(self) -> None:
        while not self._stop.is_set():
            if not self.playing or len(self.frames) < 2:
                self._wake.wait(0.2)
                self._wake.clear()
                if self._panel_pending:
                    with self._lock:
                        self._update_panels()
                continue
            with self._lock:
                i = self.index
                nxt = i + 1 if i + 1 < len(self.frames) else 0
                dt = ((self._frame_t[nxt] - self._frame_t[i]) if nxt
                      else 1.0 / self.state.session(self.session_id).frame_rate_hz)
                speed = 1.0 if self.follow_live else self.speed
            deadline = time.perf_counter() + max(dt, 1e-3) / speed
            try:
                with self._lock:
                    if self.playing:
                        self._show_frame(nxt, force_panels=False)
            except Exception as exc:  # noqa: BLE001 - keep the server alive; show what went wrong
                self.status_md.content = f"playback stopped: {type(exc).__name__}: {exc}"
                self.playing = False
            self._wake.wait(max(0.0, deadline - time.perf_counter()))
            self._wake.clear()

    # ---- drawing ----------------------------------------------------------------------------

    def _show_frame(self, i: int, *, force_panels: bool) -> None:
        """Draw frame ``i`` (caller holds the lock) and update the panels when its window changed."""
        self.index = i
        if self.stopped:
            return
        if not self.frames:
            self.status_md.content = f"recording **{self.recording}** has no frames"
            return
        frame = self.frames[i]
        pts = frame.points
        n_acc = self.colouring.accumulate
        if n_acc > 1:  # the last N frames together: one rain frame is sparse, the pattern shows over several
            pts = np.concatenate([self.frames[j].points for j in range(max(0, i - n_acc + 1), i + 1)])
        with self.target.atomic():
            if len(pts):
                self.noise_points.points = xyz(pts)
                colours, self.colour_range = colour_points(pts, self.colouring)
                self.noise_points.colors = colours
            else:
                self.noise_points.points = np.zeros((1, 3), np.float32) + np.float32(1e4)  # out of view
                self.noise_points.colors = np.zeros((1, 3), np.uint8)
            if self.show_static:
                self._draw_static(i, int(frame.bag_time_ns))
        t = float(frame.t_s)
        self._setting_slider = True
        try:
            self.time_slider.value = round(t - self._t0, 1)
        finally:
            self._setting_slider = False
        self._n_points = len(pts)
        self._show_status()
        if not self.compare_slots:
            self._update_colour_bar()
        self.viewer._view_moved(self)
        w = self.timeline.window_at(t) if self.timeline is not None else None
        if w != self.window_index or force_panels:
            self.window_index = w
            self._panel_pending = True
        if self._panel_pending:
            now = time.perf_counter()
            if force_panels or now - self._last_panel_s >= PANEL_MIN_INTERVAL_S:
                self._update_panels()

    def _show_status(self) -> None:
        """The status line: recording, frame, time, points, settings; the start-up's progress while it runs."""
        if not len(self.frames) or self.stopped:
            return
        i = self.index
        t = float(self._frame_t[i]) if i < len(self._frame_t) else self._t0
        line = (f"**{self.recording}** · frame {i + 1}/{len(self.frames)} · t = {t - self._t0:.1f} s · "
                f"{getattr(self, '_n_points', 0)} noise points · crop {self.settings.crop_size_m:g} m · "
                f"noise {self.settings.noise}{getattr(self, 'gate_note', '')}")
        if self.following is not None:
            line += "  \nfollowing the presenter (untick *Presenter* there, or tick it here, to take over)"
        if self._starting():
            line += f"  \npreparing the model: {self.startup.describe()}"
        elif self.timeline is None:
            line += f"  \nbuilding the timeline of this recording: {getattr(self, '_build_note', '') or '…'}"
        self.status_md.content = line

    def _draw_static(self, i: int, bag_time_ns: int) -> None:
        key = (self.recording, i)
        if key not in self._static_cache:
            raw = self.state.raw_frame(self.session_id, self.recording, bag_time_ns)
            noise_cfg = self.state.dataset_config(self.settings).noise
            if noise_cfg.label_field in (raw.dtype.names or ()):
                # Labelled clouds: the rain points are drawn in colour already; keep the rest.
                raw = raw[~np.isin(raw[noise_cfg.label_field], noise_cfg.rain_labels)]
            if len(raw) > MAX_STATIC_POINTS:
                raw = raw[:: int(np.ceil(len(raw) / MAX_STATIC_POINTS))]
            if len(self._static_cache) > 64:
                self._static_cache.clear()
            self._static_cache[key] = (xyz(raw), np.full((len(raw), 3), 150, np.uint8))
        p, c = self._static_cache[key]
        if len(p):
            self.static_points.points = p
            self.static_points.colors = c

    def _update_panels(self) -> None:
        """Re-send the prediction text and the three plotly panels for the current window."""
        if self.stopped:
            return
        tl, w = self.timeline, self.window_index
        t = float(self._frame_t[self.index]) if len(self._frame_t) else 0.0
        if tl is None:
            why = (self.startup.describe() if self._starting()
                   else f"building the timeline: {getattr(self, '_build_note', '') or '…'}")
            self.prediction_md.content = f"**Prediction**: waiting for the model ({why})"
            self.gates_plot.figure = panels._empty("Gate probabilities", why)
            self.mixture_plot.figure = panels._empty("Mixture pdf", why)
            self.trace_plot.figure = panels._empty("Rain rate over time", why)
            self._panel_pending = False
            self._last_panel_s = time.perf_counter()
            return
        cutoff = self.state.cutoff
        self.model_fix.update(tl)
        # Views at the same window and time (eight playing the same minutes, a browser that
        # connects) share the figures: building the three plotly figures costs tens of ms of CPU.
        key = (id(tl), tl.model_id, self.state.active_model_id, w, t, tuple(self._thresholds), tuple(self._support),
               cutoff)
        markdown, gates, mixture, trace = self.viewer.shared_panels(tl, key,
                                                                    lambda: self._build_panels(tl, w, t, cutoff))
        self.prediction_md.content = markdown
        self.gates_plot.figure = gates
        self.mixture_plot.figure = mixture
        self.trace_plot.figure = trace
        self._panel_pending = False
        self._last_panel_s = time.perf_counter()
        self.panel_updates += 1

    def _build_panels(self, tl: RecordingTimeline, w: int | None, t: float, cutoff: float) -> tuple:
        """(prediction markdown, gates, mixture and trace figures) of window ``w`` at time ``t``,
        windows at or above ``cutoff`` shown as uncertain."""
        pdfs, grid = None, self._grid
        if w is not None and self.state.active_model_id is not None and tl.model_id is not None and not tl.mismatch:
            post = self.state.model(tl.model_id).model.posterior(tl.X[w:w + 1])
            # Dense around each expert, so the drawn pdf peaks where the model's numbers say.
            grid = adaptive_grid(post.expert_weights[0], post.expert_means[0], post.expert_stds[0], self._support,
                                 view=panels.mixture_view(tl, w, self._support),
                                 marks=(*(tl.posterior[k][w] for k in ("prediction_mmh", "window_lo_mmh",
                                                                       "window_hi_mmh")), tl.target_mmh[w]))
            pdfs = np.asarray(post.component_pdfs(grid), float)[0]
        return (panels.prediction_markdown(tl, w, t, cutoff=cutoff), panels.gates_figure(tl, w, self._thresholds),
                panels.mixture_figure(tl, w, grid_mmh=grid, support_mmh=self._support, pdfs=pdfs, cutoff=cutoff),
                panels.trace_figure(tl, w, t, cutoff=cutoff))

    # ---- colouring and compare --------------------------------------------------------------

    def set_colouring(self, **changes: Any) -> None:
        """Change how points are coloured (fields of :class:`app.viewer.colouring.Colouring`);
        redraws the frame (and the compare layout)."""
        with self._lock:
            new = replace(self.colouring, **changes)
            if new == self.colouring:
                return
            self.colouring = new
            self._sync_colour_widgets()
            if self.compare_slots:
                self._draw_compare()
            elif len(self.frames):
                self._show_frame(self.index, force_panels=False)

    def _sync_colour_widgets(self) -> None:
        c = self.colouring
        self._setting_slider = True
        try:
            if c.field in self.colour_field.options:
                self.colour_field.value = c.field
            self.colour_map.value = c.colour_map
            self.colour_range_dropdown.value = "fixed" if c.range_mode == "fixed" else "per scan"
            self.colour_lo.value, self.colour_hi.value = float(c.lo), float(c.hi)
            self.colour_lo.disabled = self.colour_hi.disabled = c.range_mode != "fixed"
            self.accumulate_slider.value = int(c.accumulate)
        finally:
            self._setting_slider = False

    def _update_colour_bar(self) -> None:
        lo, hi = self.colour_range
        # Per-scan ranges move every frame: re-send the bar when it changed visibly, at most at the panels' rate.
        key = (self.colouring.field, self.colouring.colour_map, self.colouring.range_mode,
               float(f"{lo:.3g}"), float(f"{hi:.3g}"))
        if key == self._bar_key:
            return
        now = time.perf_counter()
        if (self._bar_key is not None and key[:3] == self._bar_key[:3]
                and now - getattr(self, "_bar_s", 0.0) < PANEL_MIN_INTERVAL_S):
            return
        self._bar_key, self._bar_s = key, now
        self.colour_bar.figure = colour_bar_figure(self.colouring, key[3], key[4])  # the rounded range: bars shared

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
            self.compare_slots = chosen
            self._setting_slider = True
            try:
                self.compare_checkbox.value = bool(chosen)
                for d, value in zip(self.compare_dropdowns, chosen + [NONE] * MAX_COMPARE):
                    d.value = value
            finally:
                self._setting_slider = False
            if chosen:
                self._draw_compare()
            else:
                self.compare_layout.clear()
                self.noise_points.visible = True
                self.crop_box.visible = True
                self._frame_camera(None)
                if len(self.frames):
                    self._show_frame(self.index, force_panels=False)

    def _frame_camera(self, width_m: float | None) -> None:
        """Top-down camera over ``width_m`` of layout (None: the crop box, as at the start); the
        layout sits left of the GUI panel. Only a client's own camera is moved."""
        camera = getattr(self.target, "camera", None)
        if camera is None or isinstance(self.target, viser.ViserServer):
            return
        base = max(25.0, 4.0 * self.settings.crop_size_m)
        height = base if width_m is None else max(base, 3.2 * width_m)
        shift = 0.0 if width_m is None else -0.12 * width_m  # screen right is -y: the panel covers the right
        with contextlib.suppress(Exception):  # a client that is going away
            camera.up_direction = (1.0, 0.0, 0.0)
            camera.look_at = (0.0, shift, 0.0)
            camera.position = (0.0, shift, height)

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
        values = [field_values(s.points, self.colouring.field) for s in slots]
        both = np.concatenate(values) if values else np.zeros(0)
        lo, hi = value_range(both, self.colouring)
        colours = [colour_values(v, lo, hi, self.colouring.colour_map) for v in values]
        with self.target.atomic():
            self.noise_points.visible = False
            self.static_points.visible = False
            self.crop_box.visible = False
            box = self.state.dataset_config(self.settings).box
            self.compare_layout.show(slots, colours, box.size_m, (box.z_min_m, box.z_max_m))
        self._frame_camera(len(slots) * (self.settings.crop_size_m + GAP_M))
        self.colour_range = (lo, hi)
        self._update_colour_bar()

    # ---- presenter ----------------------------------------------------------------------------

    def follow(self, recording: str, settings: DatasetSettings, index: int, presenter_id: int) -> None:
        """Show what the presenter shows (its recording, settings and frame); own playback stops."""
        with self._lock:
            if self.following != presenter_id:
                self.following = presenter_id
                self.set_playing(False)
                for handle in self._own_controls():
                    handle.disabled = True
                self.step_buttons.visible = False  # viser cannot disable a button group
            if recording != self.recording or settings != self.settings:
                self.recording, self.settings, self.index = recording, settings, index
                self._load_recording(background=True)
                self._sync_view_widgets()
            if len(self.frames):
                self._show_frame(int(np.clip(index, 0, len(self.frames) - 1)), force_panels=False)

    def unfollow(self) -> None:
        """Back to this view's own playback, from where the presenter was."""
        with self._lock:
            self.following = None
            for handle in self._own_controls():
                handle.disabled = False
            self.step_buttons.visible = True
            self.time_slider.disabled = self.speed_dropdown.disabled = self.follow_live
            self._show_status()

    @property
    def linked_to_page(self) -> bool:
        return bool(self.linked_checkbox.value)

    def _own_controls(self) -> tuple:
        """The widgets of this view's own playback (off while it follows a presenter)."""
        return (self.play_button, self.time_slider, self.speed_dropdown, self.follow_checkbox,
                self.recording_dropdown, self.crop_slider, self.noise_dropdown)

    def set_presenter_box(self, value: bool) -> None:
        if self.presenter_checkbox is not None:
            self._setting_slider = True
            try:
                self.presenter_checkbox.value = value
            finally:
                self._setting_slider = False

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
            note = getattr(self, "_build_note", "")
            if self.timeline is not None or not note:
                return None
            return {"text": note, "fraction": round(float(self.busy.value) / 100.0, 4)}

    def current_time_s(self) -> float | None:
        """Time (unix s) of the frame on screen (None before frames are there)."""
        with self._lock:
            return float(self._frame_t[self.index]) if self.index < len(self._frame_t) else None

    # ---- shutdown -------------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop this view's playback thread (its GUI and scene nodes go with its client)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5)

