"""The scene of one 3D view: :class:`SceneDrawing` (its nodes and what they show).

A view's scene holds the noise points of the frame on screen, the raw (static) points dimmed
grey, the crop box and the exclusion boxes as wireframes, and the compare layout
(:mod:`app.viewer.compare`). The drawing reads the view's :class:`app.viewer.view_state.ViewState`
(what to draw, how to colour it) and subscribes to the fields that change only the scene (static
points on or off, the point size).

Cheap pushes, so that eight views playing beside the API do not starve it:

- a frame's cloud is encoded once (positions and colours, :class:`EncodedClouds`) and shared by
  every view showing the same frame of the same recording under the same colouring;
- a view never queues a frame on top of one its client has not taken yet (:meth:`SceneDrawing.
  busy`): viser's message buffer of a client that is behind, or of a server short of CPU, still
  holds the previous cloud, and the playback clock drops the frame instead of piling them up.
"""

from __future__ import annotations

import contextlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.viewer.colouring import Colouring, colour_points, colour_values, field_values, value_range
from app.viewer.compare import GAP_M, CompareLayout, Slot
from app.viewer.scene import box_edges_between, xyz
from app.viewer.view_state import Change, ViewState

#: Most raw (static) points drawn per frame.
MAX_STATIC_POINTS = 60_000
#: Encoded clouds the views share (one per frame, colouring and accumulation shown lately).
MAX_ENCODED_CLOUDS = 64
#: Where an empty cloud is drawn (out of view: viser needs at least one point).
_NOWHERE = np.float32(1e4)


class EncodedClouds:
    """Positions and colours of the clouds the views show, made once for all of them.

    ``get(key, points, colouring)`` returns ``(xyz (N, 3) float32, colours (N, 3) uint8, (lo, hi),
    n_points)`` for the structured ``points()`` (an empty cloud: one point out of view, n_points
    0); ``key`` names them (recording, settings, last frame index, accumulation): views showing
    the same frame with the same colouring share one encoding.
    The arrays are read only."""

    def __init__(self, max_entries: int = MAX_ENCODED_CLOUDS) -> None:
        self.max_entries = int(max_entries)
        self._entries: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, tuple[float, float], int]] = OrderedDict()
        self._lock = threading.Lock()
        #: Encodings made, and requests answered from the cache (for the tests and the benchmark).
        self.made = 0
        self.shared = 0

    def get(self, key: tuple, points: Callable[[], np.ndarray], colouring: Colouring
            ) -> tuple[np.ndarray, np.ndarray, tuple[float, float], int]:
        full = (*key, colouring)
        with self._lock:
            hit = self._entries.get(full)
            if hit is not None:
                self._entries.move_to_end(full)
                self.shared += 1
                return hit
        pts = points()
        if len(pts):
            colours, rng = colour_points(pts, colouring)
            value = (xyz(pts), colours, rng, len(pts))
        else:
            value = (np.zeros((1, 3), np.float32) + _NOWHERE, np.zeros((1, 3), np.uint8), (0.0, 1.0), 0)
        for a in value[:2]:
            a.flags.writeable = False
        with self._lock:
            self._entries[full] = value
            self.made += 1
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


class SceneDrawing:
    """The scene nodes of one view in ``target``'s scene (a viser client's, or the server's for
    the shared view) and the drawing of frames, static points, boxes and the compare layout.

    Args:
        target: ``viser.ClientHandle`` or ``viser.ViserServer``.
        state: the view's state (read; ``show_static`` and ``point_size_m`` are followed).
        clouds: the encodings shared by the views (:class:`EncodedClouds`).
        client_id: the client's id (None for the shared view).
        crop_edges: the crop box's (12, 2, 3) edges to start with, m.
    """

    def __init__(self, target: Any, state: ViewState, clouds: EncodedClouds, *, client_id: int | None,
                 crop_edges: np.ndarray) -> None:
        self.target = target
        self.state = state
        self.clouds = clouds
        self.client_id = client_id
        #: (message buffer, id of the last message of the last frame pushed), see :meth:`busy`.
        self._last_push: tuple[Any, int] | None = None
        #: Frames drawn, and frames not pushed because the client had not taken the previous one.
        self.pushed = 0
        self.dropped = 0
        scene = target.scene
        self.crop_box = scene.add_line_segments("/crop_box", crop_edges, colors=(30, 30, 30),
                                                thickness=2.0, thickness_units="screen")
        self.static_points = scene.add_point_cloud("/static", np.zeros((1, 3), np.float32), colors=(150, 150, 150),
                                                   point_size=0.04, point_shading="flat", visible=False)
        self.noise_points = scene.add_point_cloud("/noise", np.zeros((1, 3), np.float32), colors=(255, 0, 0),
                                                  point_size=state.point_size_m, point_shape="circle",
                                                  point_shading="flat", precision="float32")
        self.compare_layout = CompareLayout(scene)
        self.exclusion_boxes = scene.add_line_segments("/exclusions", np.zeros((1, 2, 3), np.float32),
                                                       colors=(200, 30, 30), thickness=2.0, thickness_units="screen",
                                                       visible=False)
        state.connect(self._on_change, "show_static", "point_size_m")

    def _on_change(self, change: Change) -> None:
        if change.name == "show_static":
            self.static_points.visible = bool(change.new)
        elif change.name == "point_size_m":
            self.noise_points.point_size = self.compare_layout.point_size = float(change.new)

    # ---- boxes --------------------------------------------------------------------------------

    def show_crop_box(self, edges: np.ndarray) -> None:
        """The crop box's (12, 2, 3) edges, m."""
        self.crop_box.points = edges

    def show_exclusions(self, boxes: tuple) -> None:
        """The exclusion boxes (objects with ``lower``, ``upper``) as red wireframes; hidden without any."""
        if boxes:
            self.exclusion_boxes.points = np.concatenate([box_edges_between(b.lower, b.upper) for b in boxes])
        self.exclusion_boxes.visible = bool(boxes)

    # ---- frames -------------------------------------------------------------------------------

    def busy(self) -> bool:
        """True while the client has not yet taken the last frame pushed (viser's per-client
        buffer still holds it): a newer frame then waits or is dropped, never queued behind it.
        Always False for the shared view (its messages go to every client)."""
        last = self._last_push
        if last is None or self.client_id is None:
            return False
        buffer, mark = last
        cursor = buffer.generator_cursors.get(self.client_id)
        return cursor is not None and cursor < mark

    def draw_frame(self, key: tuple, points: Callable[[], np.ndarray]) -> tuple[int, tuple[float, float]]:
        """Draw the noise cloud named ``key`` (``points()`` makes it when no view has it encoded
        under this colouring); returns its number of points and the colour range (lo, hi) used."""
        pts, colours, rng, n = self.clouds.get(key, points, self.state.colouring)
        with self.target.atomic():
            self.noise_points.points = pts
            self.noise_points.colors = colours
        self._remember_push()
        self.pushed += 1
        return n, rng

    def _remember_push(self) -> None:
        conn = getattr(self.target, "_websock_connection", None)  # a client's own connection (viser >= 1.0)
        if conn is None or self.client_id is None:
            return
        with contextlib.suppress(AttributeError):
            buffer = conn.get_message_buffer()
            self._last_push = (buffer, buffer.message_counter - 1)

    def draw_static(self, cache: dict, key: tuple, raw: Callable[[], np.ndarray], noise_cfg: Any) -> None:
        """The raw cloud ``raw()`` dimmed grey (its labelled rain points left out: they are drawn in
        colour already), at most :data:`MAX_STATIC_POINTS`; ``cache`` (shared by the views: the raw
        clouds do not differ) keeps it by ``key``."""
        if key not in cache:
            pts = raw()
            if noise_cfg.label_field in (pts.dtype.names or ()):
                pts = pts[~np.isin(pts[noise_cfg.label_field], noise_cfg.rain_labels)]
            if len(pts) > MAX_STATIC_POINTS:
                pts = pts[:: int(np.ceil(len(pts) / MAX_STATIC_POINTS))]
            if len(cache) > 64:
                cache.clear()
            cache[key] = (xyz(pts), np.full((len(pts), 3), 150, np.uint8))
        p, c = cache[key]
        if len(p):
            self.static_points.points = p
            self.static_points.colors = c

    # ---- compare layout -----------------------------------------------------------------------

    def draw_compare(self, slots: list[Slot], box: Any, crop_size_m: float) -> tuple[float, float]:
        """The compare layout of ``slots`` (one colour range over all of them) in place of the
        playback nodes; returns that range (lo, hi)."""
        colouring = self.state.colouring
        values = [field_values(s.points, colouring.field) for s in slots]
        both = np.concatenate(values) if values else np.zeros(0)
        lo, hi = value_range(both, colouring)
        colours = [colour_values(v, lo, hi, colouring.colour_map) for v in values]
        with self.target.atomic():
            self.noise_points.visible = False
            self.static_points.visible = False
            self.crop_box.visible = False
            self.compare_layout.show(slots, colours, box.size_m, (box.z_min_m, box.z_max_m))
        self.frame_camera(len(slots) * (crop_size_m + GAP_M), crop_size_m)
        return lo, hi

    def clear_compare(self, crop_size_m: float) -> None:
        """Back to the playback nodes (and the camera over the crop box)."""
        self.compare_layout.clear()
        self.noise_points.visible = True
        self.crop_box.visible = True
        self.static_points.visible = self.state.show_static
        self.frame_camera(None, crop_size_m)

    def frame_camera(self, width_m: float | None, crop_size_m: float) -> None:
        """Top-down camera over ``width_m`` of layout (None: the crop box, as at the start); the
        layout sits left of the GUI panel. Only a client's own camera is moved."""
        camera = getattr(self.target, "camera", None)
        if camera is None or isinstance(self.target, viser.ViserServer):
            return
        base = max(25.0, 4.0 * crop_size_m)
        height = base if width_m is None else max(base, 3.2 * width_m)
        shift = 0.0 if width_m is None else -0.12 * width_m  # screen right is -y: the panel covers the right
        with contextlib.suppress(Exception):  # a client that is going away
            camera.up_direction = (1.0, 0.0, 0.0)
            camera.look_at = (0.0, shift, 0.0)
            camera.position = (0.0, shift, height)
