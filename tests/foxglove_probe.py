"""A headless Foxglove WebSocket client for the tests: it speaks the protocol the Foxglove app does
(subprotocol ``foxglove.sdk.v1``, the SDK's name for ``foxglove.websocket.v1``'s successor: JSON
``serverInfo``/``advertise``/``subscribe`` control messages, binary message-data frames), subscribes
to every advertised channel and decodes what arrives: JSON channels as dicts, protobuf channels
(``foxglove.PointCloud``, ``foxglove.SceneUpdate``) with the schema the server advertised."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import threading
import time
from typing import Any

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02


def _protobuf_class(name: str, schema_b64: str):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


class FoxgloveTestClient:
    """Connects on a thread; ``messages`` holds (topic, log_time_ns, decoded) in arrival order,
    ``channels`` the advertised channels by id, ``times`` the server's time broadcasts (ns)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.url = f"ws://{host}:{port}"
        self.messages: list[tuple[str, int, Any]] = []
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.times: list[int] = []
        self.error: BaseException | None = None
        self._decoders: dict[int, Any] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self._thread.start()

    async def _main(self) -> None:
        import websockets

        try:
            protocols = [websockets.Subprotocol(p) for p in SUBPROTOCOLS]
            async with websockets.connect(self.url, subprotocols=protocols, max_size=2**26) as ws:
                while not self._stop.is_set():
                    try:
                        raw = await asyncio.wait_for(ws.recv(), 0.2)
                    except TimeoutError:
                        continue
                    if isinstance(raw, str):
                        await self._control(ws, json.loads(raw))
                    else:
                        self._data(raw)
        except BaseException as exc:  # noqa: BLE001 - reported to the test
            self.error = exc

    async def _control(self, ws, msg: dict) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            subs = []
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
                subs.append({"id": ch["id"], "channelId": ch["id"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _data(self, raw: bytes) -> None:
        if raw[0] == OP_TIME:
            with self._lock:
                self.times.append(struct.unpack_from("<Q", raw, 1)[0])
            return
        if raw[0] != OP_MESSAGE_DATA:
            return
        sub, log_time = struct.unpack_from("<IQ", raw, 1)
        ch = self.channels[sub]
        payload = raw[13:]
        if ch["encoding"] == "json":
            value = json.loads(payload)
        elif ch["encoding"] == "protobuf":
            cls = self._decoders.get(sub)
            if cls is None:
                cls = self._decoders[sub] = _protobuf_class(ch["schemaName"], ch["schema"])
            value = cls.FromString(payload)
        else:
            value = payload
        with self._lock:
            self.messages.append((ch["topic"], log_time, value))

    def of(self, topic: str) -> list[tuple[int, Any]]:
        with self._lock:
            return [(t, v) for tp, t, v in self.messages if tp == topic]

    def wait_for(self, pred, timeout_s: float = 30.0):
        """Wait until ``pred(client)`` is true (returns it) or fail."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.error is not None:
                raise AssertionError(f"Foxglove client failed: {self.error!r}")
            out = pred(self)
            if out:
                return out
            time.sleep(0.05)
        with self._lock:
            seen = sorted({m[0] for m in self.messages})
        raise AssertionError(f"timed out after {timeout_s} s; topics seen: {seen}, channels: "
                             f"{[c['topic'] for c in self.channels.values()]}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


def cloud_points(msg) -> Any:
    """(P, 4) float32 x y z intensity of a decoded ``foxglove.PointCloud``."""
    import numpy as np

    names = [f.name for f in msg.fields]
    assert names[:4] == ["x", "y", "z", "intensity"] and msg.point_stride == 16, (names, msg.point_stride)
    return np.frombuffer(msg.data, dtype="<f4").reshape(-1, 4)
