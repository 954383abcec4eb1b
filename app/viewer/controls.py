"""The GUI of one 3D view: :class:`ViewControls`, its layout, its callbacks and its panels.

The folders *Playback*, *View*, *Colour*, *Compare* and *Model* of a view's side panel. Each
widget's callback calls one of the view's commands (``set_playing``, ``seek``, ``set_settings``,
...); the widgets show the view's :class:`app.viewer.view_state.ViewState`, to which the controls
subscribe, so a change made anywhere (a widget, the page, the presenter, a test) shows in every
widget without the view keeping copies. Writing a widget from the state does not run its callback
(``_syncing``): a rounded slider must not seek the view elsewhere.

The plotly panels (prediction, gates, mixture, trace) and the colour bar are shared by the views
at the same moment; their JSON is made once per figure (:func:`set_figure`) instead of once per
view and send.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any

import viser

from app.viewer import panels
from app.viewer.colouring import COLOUR_MAPS, MAX_ACCUMULATE, Colouring, colour_bar_figure
from app.viewer.compare import MAX_COMPARE, NONE, compare_options
from app.viewer.model_fix import ModelFixPanel
from app.viewer.view_state import Change, ViewState
from rainfall_core.errors import RainfallError
from rainfall_core.settings import CROP_SIZE_M, NOISE_MODES

SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")
#: Most often the plotly panels are re-sent during fast playback (their JSON is ~10-50 kB each).
PANEL_MIN_INTERVAL_S = 0.25
#: Step of the crop-box slider, m (also its lowest value: the rule is CROP_SIZE_M's, > 0).
CROP_SLIDER_STEP_M = 1.0
#: Most often a colour bar follows a per-scan range that drifts with every frame (a scale, not a
#: reading: the status line and the points say the rest).
COLOUR_BAR_DRIFT_INTERVAL_S = 1.0
#: Figures whose JSON is kept (the panels and colour bars the views show lately).
MAX_FIGURE_JSON = 256

_figure_json: OrderedDict[tuple[int, str], tuple[Any, str]] = OrderedDict()
_figure_json_lock = threading.Lock()


def set_figure(handle: Any, figure: Any) -> None:
    """Show ``figure`` (a plotly figure, or plotly's JSON structure as a dict, e.g.
    :func:`app.viewer.panels.trace_figure`) in the plotly ``handle``, its JSON made once for every handle with the same
    config (viser's own setter serialises it, parses it and serialises it again per assignment: a
    panel costs tens of ms of CPU that way). The figures are shared: never change one shown."""
    config = getattr(handle, "_config", None)
    key = (id(figure), json.dumps(config, sort_keys=True))
    with _figure_json_lock:
        hit = _figure_json.get(key)
        if hit is not None and hit[0] is figure:
            _figure_json.move_to_end(key)
            text = hit[1]
        else:
            text = None
    if text is None:
        plot = dict(figure) if isinstance(figure, dict) else json.loads(figure.to_json())
        if config is not None:
            plot["config"] = {**plot.get("config", {}), **config}
        text = json.dumps(plot)
        with _figure_json_lock:
            _figure_json[key] = (figure, text)  # the figure kept alive: its id cannot be reused meanwhile
            while len(_figure_json) > MAX_FIGURE_JSON:
                _figure_json.popitem(last=False)
    handle._figure = figure  # what `handle.figure` returns
    handle._plotly_json_str = text  # a synchronised property of viser's plotly handle: sent once


class ViewControls:
    """The widgets of one view in ``gui`` (a viser client's, or the server's for the shared view).

    Args:
        view: the :class:`app.viewer.playback.PlaybackView` whose commands the widgets call.
        gui: ``target.gui``.
        state: the view's state, shown by the widgets.
        session: the session (its recordings, segments, map file).
        colour_fields: the colour fields of its clouds.
        presenter: add the *Presenter* box (per-client views).
    """

    def __init__(self, view: Any, gui: Any, state: ViewState, *, session: Any, colour_fields: tuple[str, ...],
                 presenter: bool) -> None:
        self.view = view
        self.state = state
        self._syncing = False
        self._last_panel_s = 0.0
        self._bar_key: tuple | None = None
        self._bar_s = 0.0
        self._build(gui, session, colour_fields, presenter)
        self._bind()
        state.connect(self._on_change)

    # ---- layout -------------------------------------------------------------------------------

    def _build(self, gui: Any, session: Any, fields: tuple[str, ...], presenter: bool) -> None:
        s = self.state
        with gui.add_folder("Playback"):
            self.status_md = gui.add_markdown("loading…")
            self.play_button = gui.add_button("Play" if not s.playing else "Pause", icon=viser.Icon.PLAYER_PLAY)
            self.step_buttons = gui.add_button_group("Step", options=("◀ frame", "frame ▶"))
            self.time_slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0)
            self.speed_dropdown = gui.add_dropdown("Speed", options=SPEEDS, initial_value="1")
            self.follow_checkbox = gui.add_checkbox("Follow live", initial_value=False,
                                                    hint="real-time playback showing the newest frame")
            self.linked_checkbox = gui.add_checkbox(
                "Linked to the page", initial_value=True,
                hint="a window clicked in the inspector page's scatter, filter curve or trace moves this view there")
            self.presenter_checkbox = None
            if presenter:
                self.presenter_checkbox = gui.add_checkbox(
                    "Presenter", initial_value=False,
                    hint="the other viewers follow this one (recording, time, crop box) until unticked")
        with gui.add_folder("View"):
            self.recording_dropdown = gui.add_dropdown("Recording", options=tuple(r.name for r in session.recordings),
                                                       initial_value=s.recording)
            self.crop_slider = gui.add_slider("Crop box (m)", min=CROP_SLIDER_STEP_M,
                                              max=float(CROP_SIZE_M.maximum or 100.0), step=CROP_SLIDER_STEP_M,
                                              initial_value=float(s.settings.crop_size_m))
            modes = NOISE_MODES if session.map_file is not None else tuple(m for m in NOISE_MODES if m != "map")
            self.noise_dropdown = gui.add_dropdown("Noise extraction", options=modes,
                                                   initial_value=s.settings.noise if s.settings.noise in modes
                                                   else modes[0])
            self.static_checkbox = gui.add_checkbox("Static points (dimmed)", initial_value=s.show_static)
            self.point_size_slider = gui.add_slider("Point size (m)", min=0.02, max=0.3, step=0.01,
                                                    initial_value=s.point_size_m)
            self.busy = gui.add_progress_bar(0.0, visible=False, animated=True)
        with gui.add_folder("Colour"):
            self.colour_field = gui.add_dropdown("Colour by", options=fields, initial_value=fields[0])
            self.colour_map = gui.add_dropdown("Colour map", options=COLOUR_MAPS, initial_value="paper")
            self.colour_range_dropdown = gui.add_dropdown("Range", options=("per scan", "fixed"),
                                                          initial_value="per scan")
            self.colour_lo = gui.add_number("Fixed from", initial_value=0.0, step=0.5, disabled=True)
            self.colour_hi = gui.add_number("Fixed to", initial_value=100.0, step=0.5, disabled=True)
            self.accumulate_slider = gui.add_slider("Accumulate frames", min=1, max=MAX_ACCUMULATE, step=1,
                                                    initial_value=1, hint="draw the last N frames together")
            self.colour_bar = gui.add_plotly(colour_bar_figure(s.colouring, 0.0, 1.0), aspect=0.12,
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
            self.model_fix = ModelFixPanel(self.view, gui)
            self.prediction_md = gui.add_markdown("")
            config = {"displayModeBar": False, "staticPlot": False}
            empty = panels.empty_figure
            # viser 1.1 draws a plotly figure `aspect` x its width high.
            self.gates_plot = gui.add_plotly(empty("Gate probabilities", "…"), aspect=0.8, config=config)
            self.mixture_plot = gui.add_plotly(empty("Mixture pdf", "…"), aspect=0.62, config=config)
            self.trace_plot = gui.add_plotly(empty("Rain rate over time", "…"), aspect=0.75, config=config)

    # ---- callbacks: widget -> the view's commands ---------------------------------------------

    def _bind(self) -> None:
        view = self.view

        def when_user(fn):
            """``fn`` runs for the viewer's own changes, not for the state shown by the widgets."""
            def callback(event: Any) -> None:
                if not self._syncing:
                    fn(event)
            return callback

        self.play_button.on_click(lambda _: view.set_playing(not self.state.playing))
        self.step_buttons.on_click(lambda e: view.step(-1 if e.target.value.startswith("◀") else 1))
        self.time_slider.on_update(when_user(lambda _: view.seek(view.t0 + float(self.time_slider.value))))
        self.speed_dropdown.on_update(when_user(lambda _: view.set_speed(float(self.speed_dropdown.value))))
        self.follow_checkbox.on_update(when_user(lambda _: view.set_follow_live(bool(self.follow_checkbox.value))))

        def quietly(fn):  # a setting the view refuses is reported in its status line
            def call(_: Any) -> None:
                with contextlib.suppress(RainfallError):
                    fn()
            return call

        self.recording_dropdown.on_update(when_user(quietly(
            lambda: view.set_recording(str(self.recording_dropdown.value), wait=False))))
        self.crop_slider.on_update(when_user(quietly(
            lambda: view.set_settings(crop_size_m=float(self.crop_slider.value), wait=False))))
        self.noise_dropdown.on_update(when_user(quietly(
            lambda: view.set_settings(noise=str(self.noise_dropdown.value), wait=False))))
        self.static_checkbox.on_update(when_user(lambda _: view.set_show_static(bool(self.static_checkbox.value))))
        self.point_size_slider.on_update(when_user(
            lambda _: self.state.update(point_size_m=float(self.point_size_slider.value))))

        def colouring_changed(_: Any) -> None:
            fixed = self.colour_range_dropdown.value == "fixed"
            self.colour_lo.disabled = self.colour_hi.disabled = not fixed
            with contextlib.suppress(ValueError):
                view.set_colouring(field=str(self.colour_field.value), colour_map=str(self.colour_map.value),
                                   range_mode="fixed" if fixed else "scan", lo=float(self.colour_lo.value),
                                   hi=float(self.colour_hi.value), accumulate=int(self.accumulate_slider.value))

        for handle in (self.colour_field, self.colour_map, self.colour_range_dropdown, self.colour_lo,
                       self.colour_hi, self.accumulate_slider):
            handle.on_update(when_user(colouring_changed))

        def compare_changed(_: Any) -> None:
            view.set_compare([str(d.value) for d in self.compare_dropdowns] if self.compare_checkbox.value else [])

        for handle in (self.compare_checkbox, *self.compare_dropdowns):
            handle.on_update(when_user(compare_changed))

        box = self.presenter_checkbox
        if box is not None:
            box.on_update(when_user(lambda _: view.viewer.set_presenter(view.client_id if box.value else None,
                                                                         requested_by=view.client_id)))

    # ---- the state -> the widgets -------------------------------------------------------------

    @contextlib.contextmanager
    def syncing(self) -> Iterator[None]:
        """Write widgets without running their callbacks."""
        before, self._syncing = self._syncing, True
        try:
            yield
        finally:
            self._syncing = before

    def _on_change(self, change: Change) -> None:
        s = self.state
        with self.syncing():
            if change.name == "playing":
                self.play_button.label = "Pause" if s.playing else "Play"
                self.play_button.icon = viser.Icon.PLAYER_PAUSE if s.playing else viser.Icon.PLAYER_PLAY
            elif change.name == "speed":
                self.speed_dropdown.value = f"{s.speed:g}" if f"{s.speed:g}" in SPEEDS else "1"
            elif change.name == "follow_live":
                self.follow_checkbox.value = s.follow_live
                self.speed_dropdown.disabled = self.time_slider.disabled = s.follow_live
            elif change.name in ("recording", "settings"):
                self.recording_dropdown.value = s.recording
                self.crop_slider.value = float(s.settings.crop_size_m)
                if s.settings.noise in self.noise_dropdown.options:
                    self.noise_dropdown.value = s.settings.noise
            elif change.name == "show_static":
                self.static_checkbox.value = s.show_static
            elif change.name == "point_size_m":
                self.point_size_slider.value = s.point_size_m
            elif change.name == "colouring":
                self._show_colouring(s.colouring)
            elif change.name == "compare_slots":
                self.compare_checkbox.value = bool(s.compare_slots)
                for d, value in zip(self.compare_dropdowns, list(s.compare_slots) + [NONE] * MAX_COMPARE):
                    d.value = value
            elif change.name == "following":
                self._show_following(s.following is not None)

    def _show_colouring(self, c: Colouring) -> None:
        if c.field in self.colour_field.options:
            self.colour_field.value = c.field
        self.colour_map.value = c.colour_map
        self.colour_range_dropdown.value = "fixed" if c.range_mode == "fixed" else "per scan"
        self.colour_lo.value, self.colour_hi.value = float(c.lo), float(c.hi)
        self.colour_lo.disabled = self.colour_hi.disabled = c.range_mode != "fixed"
        self.accumulate_slider.value = int(c.accumulate)

    def own_controls(self) -> tuple:
        """The widgets of the view's own playback (off while it follows a presenter)."""
        return (self.play_button, self.time_slider, self.speed_dropdown, self.follow_checkbox,
                self.recording_dropdown, self.crop_slider, self.noise_dropdown)

    def _show_following(self, following: bool) -> None:
        for handle in self.own_controls():
            handle.disabled = following
        self.step_buttons.visible = not following  # viser cannot disable a button group
        if not following:
            self.time_slider.disabled = self.speed_dropdown.disabled = self.state.follow_live

    def set_presenter_box(self, value: bool) -> None:
        if self.presenter_checkbox is not None:
            with self.syncing():
                self.presenter_checkbox.value = value

    def show_time(self, t_rel_s: float) -> None:
        """The time slider at ``t_rel_s`` (s from the recording's start)."""
        with self.syncing():
            self.time_slider.value = round(t_rel_s, 1)

    def set_time_span(self, span_s: float) -> None:
        with self.syncing():
            self.time_slider.max = max(span_s, 0.1)

    # ---- status, progress, panels, colour bar -------------------------------------------------

    def show_progress(self, fraction: float | None) -> None:
        """The progress bar at ``fraction`` (0..1), hidden for None."""
        self.busy.visible = fraction is not None
        if fraction is not None:
            self.busy.value = 100.0 * float(fraction)

    @property
    def progress(self) -> float:
        """The progress bar's fraction (0..1)."""
        return float(self.busy.value) / 100.0

    def panels_due(self, force: bool) -> bool:
        """Whether the panels may be re-sent now (at most every PANEL_MIN_INTERVAL_S unless forced)."""
        return force or time.perf_counter() - self._last_panel_s >= PANEL_MIN_INTERVAL_S

    def show_panels(self, markdown: str, gates: Any, mixture: Any, trace: Any) -> None:
        self.prediction_md.content = markdown
        set_figure(self.gates_plot, gates)
        set_figure(self.mixture_plot, mixture)
        set_figure(self.trace_plot, trace)
        self._last_panel_s = time.perf_counter()

    def show_waiting(self, why: str) -> None:
        """The panels while there is no timeline: what they wait for."""
        empty = panels.empty_figure
        self.show_panels(f"**Prediction**: waiting for the model ({why})", empty("Gate probabilities", why),
                         empty("Mixture pdf", why), empty("Rain rate over time", why))

    def update_colour_bar(self, colouring: Colouring, lo: float, hi: float) -> None:
        # Per-scan ranges move every frame: re-send the bar when it changed visibly, and while only the
        # range drifts at most every COLOUR_BAR_DRIFT_INTERVAL_S.
        key = (colouring.field, colouring.colour_map, colouring.range_mode, float(f"{lo:.3g}"), float(f"{hi:.3g}"))
        if key == self._bar_key:
            return
        now = time.perf_counter()
        drifting = self._bar_key is not None and key[:3] == self._bar_key[:3]
        if drifting and now - self._bar_s < COLOUR_BAR_DRIFT_INTERVAL_S:
            return
        self._bar_key, self._bar_s = key, now
        set_figure(self.colour_bar, colour_bar_figure(colouring, key[3], key[4]))  # the rounded range: bars shared
