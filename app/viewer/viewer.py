"""The viser 3D view of a session with playback and live model panels.

What it shows (all in the sensor frame, x forward, y left, z up; camera top-down):

- the current frame's rain noise points inside the crop box, coloured by intensity from red at
  the scan's minimum to purple at its maximum (the paper's Fig. 2);
- optionally the raw cloud of the frame, dimmed grey (the static scene);
- the crop box as a wireframe, the sensor (axes) and, when the manifest declares one
  (``[vehicle]``), the vehicle body (translucent);
- side panels, in step with playback: the prediction with its +- window and error probability,
  the gate probabilities laid out as the tree, the mixture pdf with each expert's weighted
  Gaussian, and the disdrometer trace (raw, filtered) with the predicted rain, its 5-95 % band
  and a cursor at the current time.

Playback: play/pause, speed, a time slider, single-frame steps and *follow live* (real-time 1x
playback that keeps the newest frame on screen and starts over at the end of the recording, for
demos). Changing the crop box size or the noise extraction re-runs the features of the recording
on screen (the state caches them).

All scene and GUI updates go through one lock, so the playback thread, GUI callbacks and the
state's model-change notifications never interleave half an update.

Start without waiting: the constructor returns at once; the frames are decoded on demand
(:class:`app.viewer.frames.LazyFrames`: one pass over the bag index, then one message per frame
shown, a bounded cache), and the timeline (window features of the whole recording and the model's
posterior) is built on a background thread, after the service's ``startup`` (features and the
default model, see :mod:`app.startup`) is done; until then the status line and a progress bar
show how far it is.

Viewers (browser tabs) share the scene; what the server holds for one viewer is released when it
disconnects (``InspectorViewer._on_disconnect``): its record here, and once the last viewer
has gone the static-scene cache, with the freed heap handed back to the OS.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
import viser

from app.state import NOISE_MODES, DatasetSettings, InspectorState, Timeline, pdf_grid, support_of
from app.viewer import panels
from app.viewer.frames import LazyFrames
from rainfall_core.model.pdf_grid import adaptive_grid
from rainfall_core.errors import RainfallError
from app.viewer.scene import SENSOR_HEIGHT_M, box_edges, intensity_colors, xyz

SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")
#: Most often the plotly panels are re-sent during fast playback (their JSON is ~10-50 kB each).
PANEL_MIN_INTERVAL_S = 0.25
#: Most raw (static) points drawn per frame.
MAX_STATIC_POINTS = 60_000
CROP_Z_RANGE_M = (-1.0, 4.0)


class InspectorViewer:
    """A viser server over ``state`` showing one recording of one session.

    Args:
        state: the shared inspector state.
        session_id: the session to show (default: the first one).
        recording: the recording to start with (default: the first one).
        host, port: where viser listens (127.0.0.1 unless told otherwise).
        start_playing: start playback at once.
        startup: the service's background preparation (:class:`app.startup.Startup`) whose
            progress the view shows; the timeline is built once it is done.
    """

    def __init__(self, state: InspectorState, *, session_id: str | None = None, recording: str | None = None,
                 host: str = "127.0.0.1", port: int = 8080, start_playing: bool = False, startup: Any = None) -> None:
        self.state = state
        self.startup = startup
        self.session_id = session_id or state.session_ids[0]
        session = state.session(self.session_id)
        self.recording = recording or session.recordings[0].name
        self.settings: DatasetSettings = state.default_settings(self.session_id)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.index = 0
        self.playing = start_playing
        self.speed = 1.0
        self.follow_live = False
        self.show_static = False
        self.window_index: int | None = None
        self.panel_updates = 0
        self._last_panel_s = 0.0
        self._panel_pending = False
        self._setting_slider = False
        self._static_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._first_load = True
        self.frames: LazyFrames | list = []
        self._frame_t = np.zeros(0)
        self._t0 = 0.0
        self.timeline: Timeline | None = None
        #: Set once the timeline of the recording on screen is loaded (or failed to).
        self.ready = threading.Event()
        self._load_generation = 0
        #: Connected viewers: client id -> connect time (monotonic s); released on disconnect.
        self.clients: dict[int, float] = {}
        self.released = 0
        self._clients_lock = threading.Lock()

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.gui.set_panel_label("lidar-rainfall inspector")
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._load_recording(background=True)
        state.on_active_model_changed(lambda _mid: self._reload_timeline())
        self._thread = threading.Thread(target=self._playback_loop, name="rainfall-playback", daemon=True)
        self._thread.start()

    # ---- set-up -----------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        cam = self.server.initial_camera
        # A narrow field of view from high up: close to an orthographic top-down map.
        cam.fov = 0.5
        cam.position = (0.0, 0.0, max(25.0, 4.0 * self.settings.crop_size_m))
        cam.look_at = (0.0, 0.0, 0.0)
        cam.up = (1.0, 0.0, 0.0)  # x (forward) points up on the screen
        scene.add_grid("/ground", width=60.0, height=60.0, cell_size=1.0, section_size=5.0,
                       position=(0.0, 0.0, -SENSOR_HEIGHT_M), cell_color=(225, 225, 225),
                       section_color=(190, 190, 190))
        body = self.state.session(self.session_id).vehicle
        # Only a declared vehicle is drawn: a made-up car around a tripod-mounted sensor misleads.
        self.vehicle = None if body is None else scene.add_box(
            "/vehicle", color=(70, 90, 120), dimensions=body.dimensions_m, position=body.center_m, opacity=0.35,
            cast_shadow=False, receive_shadow=False)
        self.sensor = scene.add_frame("/sensor", axes_length=0.6, axes_radius=0.04, origin_radius=0.12)
        self.crop_box = scene.add_line_segments("/crop_box", self._box_points(), colors=(30, 30, 30),
                                                thickness=2.0, thickness_units="screen")
        self.static_points = scene.add_point_cloud("/static", np.zeros((1, 3), np.float32), colors=(150, 150, 150),
                                                   point_size=0.04, point_shading="flat", visible=False)
        self.noise_points = scene.add_point_cloud("/noise", np.zeros((1, 3), np.float32), colors=(255, 0, 0),
                                                  point_size=0.07, point_shape="circle", point_shading="flat",
                                                  precision="float32")

    def _box_points(self) -> np.ndarray:
        return box_edges(self.settings.crop_size_m, *CROP_Z_RANGE_M)

    def _build_gui(self) -> None:
        gui = self.server.gui
        session = self.state.session(self.session_id)
        with gui.add_folder("Playback"):
            self.status_md = gui.add_markdown("loading…")
            self.play_button = gui.add_button("Play" if not self.playing else "Pause", icon=viser.Icon.PLAYER_PLAY)
            self.step_buttons = gui.add_button_group("Step", options=("◀ frame", "frame ▶"))
            self.time_slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0)
            self.speed_dropdown = gui.add_dropdown("Speed", options=SPEEDS, initial_value="1")
            self.follow_checkbox = gui.add_checkbox("Follow live", initial_value=False,
                                                    hint="real-time playback showing the newest frame")
        with gui.add_folder("View"):
            self.recording_dropdown = gui.add_dropdown("Recording", options=tuple(r.name for r in session.recordings),
                                                       initial_value=self.recording)
            self.crop_slider = gui.add_slider("Crop box (m)", min=4.0, max=40.0, step=1.0,
                                              initial_value=float(self.settings.crop_size_m))
            modes = NOISE_MODES if session.map_file is not None else tuple(m for m in NOISE_MODES if m != "map")
            self.noise_dropdown = gui.add_dropdown("Noise extraction", options=modes,
                                                   initial_value=self.settings.noise if self.settings.noise in modes
                                                   else modes[0])
            self.static_checkbox = gui.add_checkbox("Static points (dimmed)", initial_value=False)
            self.point_size_slider = gui.add_slider("Point size (m)", min=0.02, max=0.3, step=0.01, initial_value=0.07)
            self.busy = gui.add_progress_bar(0.0, visible=False, animated=True)
        with gui.add_folder("Model"):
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
                    self.set_recording(str(self.recording_dropdown.value))

        @self.crop_slider.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                with contextlib.suppress(RainfallError):
                    self.set_settings(crop_size_m=float(self.crop_slider.value))

        @self.noise_dropdown.on_update
        def _(_: Any) -> None:
            if not self._setting_slider:
                with contextlib.suppress(RainfallError):
                    self.set_settings(noise=str(self.noise_dropdown.value))

        @self.static_checkbox.on_update
        def _(_: Any) -> None:
            with self._lock:
                self.show_static = bool(self.static_checkbox.value)
                self.static_points.visible = self.show_static
                self._show_frame(self.index, force_panels=False)

        @self.point_size_slider.on_update
        def _(_: Any) -> None:
            self.noise_points.point_size = float(self.point_size_slider.value)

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
                self.frames = LazyFrames.open(self.state.session(self.session_id), self.recording,
                                              self.state.dataset_config(self.settings))
                self._frame_t = self.frames.t_s
                self._t0 = float(self._frame_t[0]) if len(self._frame_t) else 0.0
                self._set_slider_span()
                self._static_cache.clear()
                self.crop_box.points = self._box_points()
                self.ready.clear()
                later = background and (self._starting() or not self.state.timeline_ready(self.settings, self.recording))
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

    def _install_timeline(self, timeline: Timeline) -> None:
        """Show ``timeline`` (caller holds the lock): frame times, model, panels."""
        self.timeline = timeline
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
        """Wait for the service's start-up (showing its progress), then build and show the timeline."""
        try:
            while self._starting():
                with self._lock:
                    self.busy.visible = True
                    self.busy.value = 100.0 * float(self.startup.progress)
                    self._show_status()
                self.startup.wait(1.0)
            timeline = self.state.timeline(self.settings, self.recording)  # outside the lock: may take long
            with self._lock:
                if generation == self._load_generation:
                    self._install_timeline(timeline)
        except Exception as exc:  # noqa: BLE001 - the view keeps running and says why
            with self._lock:
                self.status_md.content = f"**could not build the timeline:** {exc}"
            self.ready.set()
        finally:
            with self._lock:
                if generation == self._load_generation:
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
            self._grid, self._support = np.linspace(0.0, 400.0, 10), (0.0, 400.0)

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

    def set_recording(self, name: str) -> None:
        """Show another recording of the session (from its start)."""
        self.state.recording(self.session_id, name)
        with self._lock:
            if name != self.recording:
                self._switch(recording=name, settings=self.settings, index=0)

    def set_settings(self, *, crop_size_m: float | None = None, noise: str | None = None) -> None:
        """Change the crop box size and/or the noise extraction; re-runs the features on screen."""
        with self._lock:
            new = replace(self.settings,
                          crop_size_m=self.settings.crop_size_m if crop_size_m is None else float(crop_size_m),
                          noise=self.settings.noise if noise is None else noise)
            if new != self.settings:
                self.state.validate_settings(new)
                self._switch(recording=self.recording, settings=new, index=self.index)
                self.state.set_view_settings(new)

    def _switch(self, *, recording: str, settings: DatasetSettings, index: int) -> None:
        """Load another recording or setting; if its features cannot be computed (e.g. ``label``
        noise on a cloud without labels), say why in the status line and keep what was shown."""
        old = (self.recording, self.settings, self.index)
        self.recording, self.settings, self.index = recording, settings, index
        try:
            self._load_recording(background=self._starting())
        except RainfallError as exc:
            self.recording, self.settings, self.index = old
            self._load_recording(background=self._starting())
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
            self._show_frame(int(np.clip(self.index + n, 0, len(self.frames) - 1)), force_panels=True)

    def seek(self, t_s: float) -> None:
        """Show the frame nearest ``t_s`` (absolute time, s)."""
        with self._lock:
            if not self.frames:
                return
            i = int(np.clip(np.searchsorted(self._frame_t, t_s), 0, len(self.frames) - 1))
            if i > 0 and abs(self._frame_t[i - 1] - t_s) < abs(self._frame_t[i] - t_s):
                i -= 1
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
                dt = (self._frame_t[nxt] - self._frame_t[i]) if nxt else 1.0 / self.state.session(self.session_id).frame_rate_hz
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
        if not self.frames:
            self.status_md.content = f"recording **{self.recording}** has no frames"
            return
        frame = self.frames[i]
        pts = frame.points
        with self.server.atomic():
            if len(pts):
                self.noise_points.points = xyz(pts)
                self.noise_points.colors = intensity_colors(pts["intensity"] if "intensity" in (pts.dtype.names or ())
                                                            else np.zeros(len(pts)))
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
        if not len(self.frames):
            return
        i = self.index
        t = float(self._frame_t[i]) if i < len(self._frame_t) else self._t0
        line = (f"**{self.recording}** · frame {i + 1}/{len(self.frames)} · t = {t - self._t0:.1f} s · "
                f"{getattr(self, '_n_points', 0)} noise points · crop {self.settings.crop_size_m:g} m · "
                f"noise {self.settings.noise}")
        if self._starting():
            line += f"  \npreparing the model: {self.startup.describe()}"
        elif self.timeline is None:
            line += "  \nbuilding the timeline of this recording…"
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
        tl, w = self.timeline, self.window_index
        t = float(self._frame_t[self.index]) if len(self._frame_t) else 0.0
        if tl is None:
            why = self.startup.describe() if self._starting() else "building the timeline…"
            self.prediction_md.content = f"**Prediction**: waiting for the model ({why})"
            self.gates_plot.figure = panels._empty("Gate probabilities", why)
            self.mixture_plot.figure = panels._empty("Mixture pdf", why)
            self.trace_plot.figure = panels._empty("Rain rate over time", why)
            self._panel_pending = False
            self._last_panel_s = time.perf_counter()
            return
        self.prediction_md.content = panels.prediction_markdown(tl, w, t)
        pdfs, grid = None, self._grid
        if w is not None and self.state.active_model_id is not None and tl.model_id is not None:
            post = self.state.model(tl.model_id).model.posterior(tl.X[w:w + 1])
            # Dense around each expert, so the drawn pdf peaks where the model's numbers say.
            grid = adaptive_grid(post.expert_weights[0], post.expert_means[0], post.expert_stds[0], self._support,
                                 view=panels.mixture_view(tl, w, self._support),
                                 marks=(tl.prediction_mmh[w], tl.window_lo_mmh[w], tl.window_hi_mmh[w],
                                        tl.target_mmh[w]))
            pdfs = np.asarray(post.component_pdfs(grid), float)[0]
        self.gates_plot.figure = panels.gates_figure(tl, w, self._thresholds)
        self.mixture_plot.figure = panels.mixture_figure(tl, w, grid_mmh=grid, support_mmh=self._support,
                                                         pdfs=pdfs)
        self.trace_plot.figure = panels.trace_figure(tl, w, t)
        self._panel_pending = False
        self._last_panel_s = time.perf_counter()
        self.panel_updates += 1

    # ---- viewers ----------------------------------------------------------------------------

    # Async callbacks run on viser's event loop in arrival order, so a quick reconnect can never
    # see its disconnect handled before its connect (thread-pool callbacks may swap them).
    async def _on_connect(self, client: Any) -> None:
        with self._clients_lock:
            self.clients[int(client.client_id)] = time.monotonic()

    async def _on_disconnect(self, client: Any) -> None:
        with self._clients_lock:
            self.clients.pop(int(client.client_id), None)
            self.released += 1
            last = not self.clients
        if last:  # off the event loop: it takes the scene lock and a garbage collection
            threading.Thread(target=self._release_idle, name="rainfall-viewer-release", daemon=True).start()

    def _release_idle(self) -> None:
        """No viewer is left: drop the static-scene cache (rebuilt on demand) and hand the freed
        memory back to the OS."""
        with self._lock:
            with self._clients_lock:
                if self.clients:
                    return
            self._static_cache.clear()
        gc.collect()
        _return_freed_memory()

    # ---- shutdown ---------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop playback and the viser server."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        self.server.stop()


def _return_freed_memory() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere): without it
    the process keeps the peak of many viewers' message buffers as its RSS for good."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
