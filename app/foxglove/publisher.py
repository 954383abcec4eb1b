"""The Foxglove WebSocket server of ``rainfall serve --foxglove [HOST:]PORT`` and its channels.

Built on the Foxglove SDK for Python (``foxglove-sdk``, MIT): its WebSocket server speaks the
protocol the Foxglove app connects to ("Open connection" -> Foxglove WebSocket ->
``ws://localhost:8765``). The topics are those of :mod:`rainfall_core.io.estimate_topics`:

* ``/rainfall/noise``: ``foxglove.PointCloud`` (float32 x y z intensity, frame ``lidar``): the
  cropped rain-noise cloud the features are made of;
* ``/rainfall/boxes``: ``foxglove.SceneUpdate``: the crop box and the exclusion boxes (translucent
  cubes), sent again every few seconds so that a client connecting later sees them;
* ``/rainfall/estimate``, ``/rainfall/error_probability``, ``/rainfall/gate_probabilities``,
  ``/rainfall/expert_weights``, ``/rainfall/disdrometer``: JSON with the JSON schemas of
  ``estimate_topics.json_schema`` (schema names ``rainfall_msgs/RainEstimate`` ...);
* ``/rainfall/estimate_status``: JSON, at every moment shown: whether an estimate of it is
  published and, if not, why (a model trained with other settings than the view's: the page's note).

Every message is logged at the sensor's time (``log_time``) and carries it (``timestamp``).
Operator problems (a silent sensor, refused packets) go out as Foxglove status messages.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rainfall_core.errors import ConfigError
from rainfall_core.io import estimate_topics as T

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Seconds between two repeats of the boxes (a scene entity reaches only the clients connected).
BOXES_EVERY_S = 2.0
_FIELDS = ("x", "y", "z", "intensity")


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8765``, ``0.0.0.0:8765``, ``[::1]:8765``) -> (host, port); the host
    defaults to 127.0.0.1 (this machine only). ConfigError naming ``--foxglove`` otherwise."""
    raw = text.strip()
    host, port_text = DEFAULT_HOST, raw
    if raw.startswith("["):
        close = raw.find("]")
        if close < 0 or raw[close + 1:close + 2] != ":":
            raise ConfigError(f"--foxglove {text!r}: an IPv6 address is written [ADDRESS]:PORT")
        host, port_text = raw[1:close], raw[close + 2:]
    elif ":" in raw:
        host, _, port_text = raw.rpartition(":")
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"--foxglove {text!r}: give [HOST:]PORT with a port in 1..65535 (default {DEFAULT_PORT})")
    return host or DEFAULT_HOST, int(port_text)


def check_address(host: str, port: int) -> None:
    """Refuse at once a Foxglove port that is taken or a host that is not this machine's."""
    from app.ports import listen

    listen(host, port, "--foxglove").close()


class FoxglovePublisher:
    """A Foxglove WebSocket server on ``host:port`` with the estimate topics (thread-safe).

    ``playback``: the server advertises the Time capability and ``broadcast_time`` moves the
    Foxglove app's clock (session playback, driven by the inspector's time cursor).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "lidar-rainfall",
                 playback: bool = False) -> None:
        import foxglove
        from foxglove.channels import PointCloudChannel, SceneUpdateChannel

        self.host = host
        self.context = foxglove.Context()
        caps = [foxglove.Capability.Time] if playback else []
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                capabilities=caps)
        except RuntimeError as exc:
            why = str(exc).removeprefix("FoxgloveError: ")
            raise ConfigError(f"cannot listen on {host}:{port} for --foxglove ({why}); choose another port") from None
        self.port = int(self.server.port)
        self._lock = threading.Lock()
        self.noise = PointCloudChannel(T.NOISE_TOPIC, context=self.context)
        self.boxes = SceneUpdateChannel(T.BOXES_TOPIC, context=self.context)
        self.json: dict[str, Any] = {}
        for topic in (*T.WINDOW_TOPICS, T.STATUS_TOPIC, T.DISDROMETER_TOPIC):
            schema = T.json_schema(topic)
            self.json[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                              data=json.dumps(schema).encode()),
                message_encoding="json", context=self.context)
        self.counts: dict[str, int] = {}
        self._status_ids: set[str] = set()
        self._boxes: list[T.Box] = []
        self._boxes_sent_s = -1e18

    @property
    def url(self) -> str:
        shown = "localhost" if self.host in ("127.0.0.1", "0.0.0.0", "::") else self.host
        return f"ws://{shown}:{self.port}"

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def cloud(self, points: np.ndarray, stamp_ns: int) -> None:
        """Publish a noise cloud (structured array with x y z [intensity]) at ``stamp_ns``."""
        from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud, Timestamp

        names = points.dtype.names or ()
        packed = np.zeros(len(points), dtype=[(k, "<f4") for k in _FIELDS])
        for k in _FIELDS:
            if k in names:
                packed[k] = points[k]
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        msg = PointCloud(timestamp=Timestamp(sec, nsec), frame_id=T.FRAME_ID, point_stride=16,
                         fields=[PackedElementField(name=k, offset=4 * i, type=PackedElementFieldNumericType.Float32)
                                 for i, k in enumerate(_FIELDS)], data=packed.tobytes())
        with self._lock:
            self.noise.log(msg, log_time=int(stamp_ns))
            self._count(T.NOISE_TOPIC)

    def set_boxes(self, boxes: Sequence[T.Box]) -> None:
        """The crop and exclusion boxes (published now and repeated every ``BOXES_EVERY_S``)."""
        with self._lock:
            self._boxes = list(boxes)
            self._boxes_sent_s = -1e18

    def boxes_due(self, stamp_ns: int) -> None:
        """Publish the boxes at ``stamp_ns`` if they changed or were last sent ``BOXES_EVERY_S`` ago."""
        from foxglove.messages import (
            Color,
            CubePrimitive,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            Timestamp,
            Vector3,
        )

        with self._lock:
            t = stamp_ns * 1e-9
            if not self._boxes or abs(t - self._boxes_sent_s) < BOXES_EVERY_S:
                return
            self._boxes_sent_s = t
            sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
            entities = [SceneEntity(timestamp=Timestamp(sec, nsec), frame_id=T.FRAME_ID, id=b.name, cubes=[
                CubePrimitive(pose=Pose(position=Vector3(x=b.centre_m[0], y=b.centre_m[1], z=b.centre_m[2]),
                                        orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                              size=Vector3(x=b.size_m[0], y=b.size_m[1], z=b.size_m[2]),
                              color=Color(r=b.rgba[0], g=b.rgba[1], b=b.rgba[2], a=b.rgba[3]))])
                for b in self._boxes]
            self.boxes.log(SceneUpdate(entities=entities), log_time=int(stamp_ns))
            self._count(T.BOXES_TOPIC)

    def window(self, fields: Mapping[str, Mapping[str, Any]], stamp_ns: int) -> None:
        """Publish a window's estimate topics (``estimate_topics.window_fields``) at ``stamp_ns``."""
        with self._lock:
            for topic in T.WINDOW_TOPICS:
                self.json[topic].log(T.json_message(fields[topic], stamp_ns), log_time=int(stamp_ns))
                self._count(topic)

    def status(self, fields: Mapping[str, Any], stamp_ns: int) -> None:
        """Publish whether the moment ``stamp_ns`` has an estimate (``estimate_topics.status_fields``)."""
        with self._lock:
            self.json[T.STATUS_TOPIC].log(T.json_message(fields, stamp_ns), log_time=int(stamp_ns))
            self._count(T.STATUS_TOPIC)

    def reading(self, t_s: float, rate_mmh: float) -> None:
        """Publish a disdrometer reading at its own time."""
        stamp = int(round(t_s * 1e9))
        with self._lock:
            self.json[T.DISDROMETER_TOPIC].log(T.json_message({"rate_mmh": float(rate_mmh)}, stamp), log_time=stamp)
            self._count(T.DISDROMETER_TOPIC)

    def time(self, stamp_ns: int) -> None:
        """Move the Foxglove app's clock (playback)."""
        self.server.broadcast_time(int(stamp_ns))

    def problems(self, messages: Sequence[str]) -> None:
        """Show the operator's problems as Foxglove status messages (warnings; cleared when gone)."""
        from foxglove import StatusLevel

        ids = {f"problem-{hash(m) & 0xFFFFFFFF:08x}": m for m in messages}
        gone = sorted(self._status_ids - set(ids))
        if gone:
            self.server.remove_status(gone)
        for sid, m in ids.items():
            if sid not in self._status_ids:
                self.server.publish_status(m, StatusLevel.Warning, id=sid)
        self._status_ids = set(ids)

    def stop(self) -> None:
        self.server.stop()
