"""The viser 3D view of a session: :class:`InspectorViewer`, the server and its playbacks.

By default every browser that connects gets its own playback (:class:`app.viewer.playback.
PlaybackView` on viser's client-scoped GUI and scene): its own recording, time, speed, crop box,
colouring and compare layout. A viewer who ticks *Presenter* is followed by all the others
(recording, settings and the frame on screen) until the box is unticked; ticking it elsewhere
hands the role over. ``per_client=False`` gives the former single playback everyone shares (one
server-scoped view), for scripts and benchmarks.

Shared by all views, drawn once at the server level: the ground grid, the sensor's axes and the
vehicle body when the manifest declares one (``[vehicle]``). The view of a browser is released
when it disconnects (``_on_disconnect``): its playback thread, its record here, and once the
last viewer has gone the static-scene cache, with the freed heap handed back to the OS.

The view's public methods (``step``, ``seek``, ``set_playing``, ``set_settings``, ...) and
attributes (``timeline``, ``frames``, ``index``, the GUI handles) act on the *primary* view: the
shared one, else the presenter's, else the most recently connected browser's.
"""

from __future__ import annotations

import ctypes
import gc
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import viser

from app.state import InspectorState
from app.viewer.drawing import EncodedClouds
from app.viewer.frames import SHARED_CACHED_FRAMES, LazyFrames
from app.viewer.playback import PlaybackView, available_fields_of
from app.viewer.scene import SENSOR_HEIGHT_M

#: Recordings (under one setting each) whose decoded frames the views share at a time.
MAX_SHARED_RECORDINGS = 4
#: Panel sets (prediction, gates, mixture, trace of one window at one time) the views share.
MAX_SHARED_PANELS = 128


class InspectorViewer:
    """A viser server over ``state`` showing one session.

    Args:
        state: the shared inspector state.
        session_id: the session to show (default: the first one).
        recording: the recording a view starts with (default: the first one).
        host, port: where viser listens (127.0.0.1 unless told otherwise).
        start_playing: views start playing at once.
        startup: the service's background preparation (:class:`app.startup.Startup`) whose
            progress the views show; their timelines are built once it is done.
        per_client: one playback per browser (default) or one shared by all.
    """

    def __init__(self, state: InspectorState, *, session_id: str | None = None, recording: str | None = None,
                 host: str = "127.0.0.1", port: int = 8080, start_playing: bool = False, startup: Any = None,
                 per_client: bool = True) -> None:
        self.state = state
        self.startup = startup
        self.session_id = session_id or state.session_ids[0]
        self.per_client = per_client
        self._recording = recording
        self._start_playing = start_playing
        self._static_cache: dict[tuple[str, int], tuple[Any, Any]] = {}
        #: The frames the views show, by (recording, settings): one decoded-frame cache for all.
        self._frames: dict[tuple[str, Any], LazyFrames] = {}
        self._frames_lock = threading.Lock()
        #: The clouds the views draw, encoded once for all the views showing the same frame.
        self.encoded_clouds = EncodedClouds()
        #: Plotly panels of the views by window and time (PlaybackView._update_panels), the newest last.
        self._panels: OrderedDict[tuple, tuple[Any, tuple]] = OrderedDict()
        self._panels_lock = threading.Lock()
        #: Connected viewers: client id -> connect time (monotonic s); released on disconnect.
        self.clients: dict[int, float] = {}
        self.released = 0
        self._clients_lock = threading.Lock()
        #: Per-client views by client id (per_client), in connection order.
        self.views: dict[int, PlaybackView] = {}
        self.presenter_id: int | None = None
        self._presenter_moved = threading.Event()
        #: Called with a view each time it shows a frame, under the view's lock (take a note only).
        self.on_view_moved: list[Callable[[PlaybackView], None]] = []
        #: The Foxglove playback the page's cursor drives when no view is open (``serve --foxglove``).
        self.foxglove: Any = None
        self._stopping = threading.Event()
        self.colour_fields = available_fields_of(state.session(self.session_id))

        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.server.gui.set_panel_label("lidar-rainfall inspector")
        self._build_shared_scene()
        self.shared: PlaybackView | None = None
        if not per_client:
            self.shared = PlaybackView(self, self.server, recording=recording, start_playing=start_playing)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        state.on_active_model_changed(lambda _mid: self._each_view(lambda v: v.on_active_model_changed()))
        state.on_cutoff_changed(lambda _c: self._each_view(lambda v: v.on_cutoff_changed()))
        self._follower_thread = threading.Thread(target=self._propagate_presenter, name="rainfall-presenter",
                                                 daemon=True)
        self._follower_thread.start()

    # ---- set-up -----------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _build_shared_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        cam = self.server.initial_camera
        # A narrow field of view from high up: close to an orthographic top-down map.
        cam.fov = 0.5
        cam.position = (0.0, 0.0, max(25.0, 4.0 * self.state.default_settings(self.session_id).crop_size_m))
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

    # ---- views ------------------------------------------------------------------------------

    @property
    def primary(self) -> PlaybackView | None:
        """The view the viewer's own methods act on: shared, presenter's, else the newest client's."""
        if self.shared is not None:
            return self.shared
        with self._clients_lock:
            if self.presenter_id is not None and self.presenter_id in self.views:
                return self.views[self.presenter_id]
            return next(reversed(self.views.values()), None)

    def _each_view(self, fn) -> None:
        with self._clients_lock:
            views = list(self.views.values())
        if self.shared is not None:
            views.append(self.shared)
        for v in views:
            if not v.stopped:
                fn(v)

    def view_of(self, client_id: int) -> PlaybackView:
        with self._clients_lock:
            return self.views[client_id]

    def wait_for_view(self, count: int = 1, timeout_s: float = 30.0) -> list[PlaybackView]:
        """Block until at least ``count`` per-client views exist; returns them in connection order."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._clients_lock:
                views = list(self.views.values())
            if len(views) >= count and all(v.made.is_set() for v in views):  # registered while being made
                return views
            time.sleep(0.02)
        raise TimeoutError(f"{count} viewers did not connect within {timeout_s} s")

    def __getattr__(self, name: str) -> Any:
        # Only for what the viewer itself lacks: the primary view's attributes (timeline, frames, ...).
        if name.startswith("__") or name in ("shared", "views", "presenter_id", "_clients_lock"):
            raise AttributeError(name)
        view = self.primary
        if view is None:
            raise AttributeError(f"'{name}': no viewer is connected yet (per-client playback)")
        return getattr(view, name)

    def step(self, n: int) -> None:
        if (v := self.primary) is not None:
            v.step(n)

    def seek(self, t_s: float) -> None:
        if (v := self.primary) is not None:
            v.seek(t_s)

    def set_playing(self, playing: bool) -> None:
        if (v := self.primary) is not None:
            v.set_playing(playing)

    def set_follow_live(self, follow: bool) -> None:
        if (v := self.primary) is not None:
            v.set_follow_live(follow)

    def set_settings(self, *, crop_size_m: float | None = None, noise: str | None = None) -> None:
        if (v := self.primary) is not None:
            v.set_settings(crop_size_m=crop_size_m, noise=noise)

    def set_recording(self, name: str) -> None:
        if (v := self.primary) is not None:
            v.set_recording(name)

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        v = self.primary
        return v.wait_ready(timeout_s) if v is not None else False

    def page_targets(self) -> list[PlaybackView]:
        """The views a click on the page moves: the shared one; else the presenter's (the others
        follow it); else every view whose *Linked to the page* box is ticked."""
        if self.shared is not None:
            return [self.shared]
        with self._clients_lock:
            if self.presenter_id is not None and self.presenter_id in self.views:
                return [self.views[self.presenter_id]]
            return [v for v in self.views.values() if v.linked_to_page and not v.stopped]

    def views_state(self) -> dict[str, Any]:
        """Where every view is (``GET /api/view``: :func:`app.viewer.page_link.views_state`)."""
        from app.viewer.page_link import views_state

        return views_state(self)

    def move(self, *, recording: str | None = None, t_s: float | None = None,
             colouring: dict[str, Any] | None = None) -> dict[str, Any]:
        """A click on the page (``POST /api/view``: :func:`app.viewer.page_link.move_views`)."""
        from app.viewer.page_link import move_views

        return move_views(self, recording=recording, t_s=t_s, colouring=colouring)

    # ---- presenter ----------------------------------------------------------------------------

    def set_presenter(self, client_id: int | None, *, requested_by: int | None = None) -> None:
        """Make ``client_id``'s view the presenter (the others follow it), or none (each its own).

        ``requested_by``: the view whose box changed; unticking a box that is not the presenter's
        changes nothing."""
        with self._clients_lock:
            if client_id is None and requested_by is not None and requested_by != self.presenter_id:
                return
            if client_id is not None and client_id not in self.views:
                raise KeyError(f"no viewer {client_id}")
            self.presenter_id = client_id
            views = dict(self.views)
        for cid, v in views.items():
            v.set_presenter_box(cid == client_id)
            if client_id is None or cid == client_id:
                if v.following is not None:
                    v.unfollow()
        if client_id is not None:
            self._presenter_moved.set()

    def _view_moved(self, view: PlaybackView) -> None:
        """A view showed a frame (called under its lock): followers catch up off this thread, and
        ``on_view_moved`` callbacks (the Foxglove playback) take note."""
        if view.client_id is not None and view.client_id == self.presenter_id:
            self._presenter_moved.set()
        for callback in list(self.on_view_moved):
            callback(view)

    def _propagate_presenter(self) -> None:
        while not self._stopping.is_set():
            if not self._presenter_moved.wait(0.5):
                continue
            self._presenter_moved.clear()
            with self._clients_lock:
                pid = self.presenter_id
                presenter = self.views.get(pid) if pid is not None else None
                followers = [v for cid, v in self.views.items() if cid != pid]
            if presenter is None or pid is None:
                continue
            recording, settings, index = presenter.position()
            for v in followers:
                try:
                    v.follow(recording, settings, index, pid)
                except Exception as exc:  # noqa: BLE001 - one follower's failure must not stop the others
                    v.status_md.content = f"could not follow the presenter: {exc}"

    def frames_of(self, recording: str, settings: Any) -> LazyFrames:
        """The frames of ``recording`` under ``settings`` (DatasetSettings), shared by the views:
        a browser that connects, or eight watching the same minutes, find them decoded instead of
        opening the bag again (~50 ms and more a time on a large bag). The newest few kept."""
        key = (recording, settings)
        with self._frames_lock:  # held while opening: two views asking at once open it once
            frames = self._frames.pop(key, None)
            if frames is None:
                frames = LazyFrames.open(self.state.session(self.session_id), recording,
                                         self.state.dataset_config(settings), max_cached=SHARED_CACHED_FRAMES)
            self._frames[key] = frames  # the newest last
            while len(self._frames) > MAX_SHARED_RECORDINGS:
                self._frames.pop(next(iter(self._frames)))
            return frames

    def shared_panels(self, timeline: Any, key: tuple, build: Callable[[], tuple]) -> tuple:
        """The panels ``build()`` makes for ``timeline`` at ``key`` (its window, time, model),
        made once for all the views that show the same (they only read the figures)."""
        with self._panels_lock:
            hit = self._panels.get(key)
            if hit is not None and hit[0] is timeline:
                self._panels.move_to_end(key)
                return hit[1]
        value = build()  # outside the lock: other views' panels need not wait
        with self._panels_lock:
            self._panels[key] = (timeline, value)
            self._panels.move_to_end(key)
            while len(self._panels) > MAX_SHARED_PANELS:
                self._panels.popitem(last=False)
        return value

    # ---- viewers ----------------------------------------------------------------------------

    # Async callbacks run on viser's event loop in arrival order, so a quick reconnect can never
    # see its disconnect handled before its connect (thread-pool callbacks may swap them).
    async def _on_connect(self, client: Any) -> None:
        cid = int(client.client_id)
        with self._clients_lock:
            self.clients[cid] = time.monotonic()
        if self.per_client:  # building its GUI takes a moment: off the event loop
            threading.Thread(target=self._add_view, args=(client,), name=f"rainfall-view-{cid}", daemon=True).start()

    def _add_view(self, client: Any) -> None:
        cid = int(client.client_id)
        with self._clients_lock:
            if cid not in self.clients:
                return  # gone already
            presenter = self.presenter_id
        def register(view: PlaybackView) -> None:  # before its first frame: the page can move it from then on
            with self._clients_lock:
                if cid in self.clients:
                    self.views[cid] = view

        view = PlaybackView(self, client, client_id=cid, recording=self._recording, start_playing=self._start_playing,
                            on_created=register)
        with self._clients_lock:
            gone = cid not in self.clients
            if gone:
                self.views.pop(cid, None)
        if gone:
            view.stop()
        elif presenter is not None:
            self._presenter_moved.set()

    async def _on_disconnect(self, client: Any) -> None:
        cid = int(client.client_id)
        with self._clients_lock:
            self.clients.pop(cid, None)
            view = self.views.pop(cid, None)
            was_presenter = cid == self.presenter_id
            self.released += 1
            last = not self.clients
        if view is not None or was_presenter or last:  # off the event loop: joins threads, collects garbage
            threading.Thread(target=self._release, args=(view, was_presenter, last), name="rainfall-viewer-release",
                             daemon=True).start()

    def _release(self, view: PlaybackView | None, was_presenter: bool, last: bool) -> None:
        if view is not None:
            view.stop()
        if was_presenter:
            self.set_presenter(None)
        if last:
            self._release_idle()

    def _release_idle(self) -> None:
        """No viewer is left: drop the static-scene cache (rebuilt on demand) and hand the freed
        memory back to the OS."""
        with self._clients_lock:
            if self.clients:
                return
        self._static_cache.clear()
        with self._frames_lock:
            self._frames.clear()
        self.encoded_clouds.clear()
        with self._panels_lock:
            self._panels.clear()
        gc.collect()
        _return_freed_memory()

    # ---- shutdown ---------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop every playback and the viser server."""
        self._stopping.set()
        self._each_view(lambda v: v.stop())
        self._follower_thread.join(timeout=5)
        self.server.stop()


def _return_freed_memory() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere): without it
    the process keeps the peak of many viewers' message buffers as its RSS for good."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
