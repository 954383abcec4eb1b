"""A headless viser client: connects like the browser does and records what the server sends.

It decodes viser's wire format (zstd-compressed msgpack followed by raw, 8-byte aligned binary
buffers). Used by the tests and ``benchmarks/bench_server.py`` to check what a viewer client
actually receives (a test client: it lives with the tests, not in the application).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.sync.client import connect
from websockets.typing import Subprotocol


def decode_frame(data: bytes) -> list[dict[str, Any]]:
    """The messages of one websocket frame, numpy buffers decoded into arrays."""
    n_inner = int.from_bytes(data[0:8], "little")
    n_comp = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[16:16 + n_comp], max_output_size=n_inner)
    payload = msgspec.msgpack.decode(inner)
    offset = 16 + n_comp
    buffers = []
    for length in payload["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(data[offset:offset + length])
        offset += length

    def resolve(obj: Any) -> Any:
        if isinstance(obj, dict):
            if "__binary_index" in obj and "dtype" in obj:
                return np.frombuffer(buffers[obj["__binary_index"]], dtype=np.dtype(obj["dtype"]))
            return {k: resolve(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [resolve(v) for v in obj]
        return obj

    return [resolve(m) for m in payload["messages"]]


class ViserTestClient:
    """Connects to a viser server and records every message it receives (on a thread)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.messages: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._ws = connect(f"ws://{host}:{port}", subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
                           max_size=None, open_timeout=10)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for data in self._ws:
                if isinstance(data, bytes):
                    decoded = decode_frame(data)
                    with self._lock:
                        self.messages.extend(decoded)
        except Exception:  # connection closed
            pass

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], *, timeout_s: float = 10.0,
                 start: int = 0) -> dict[str, Any]:
        """The first message from index ``start`` on that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for m in self.messages[start:]:
                    if predicate(m):
                        return m
            time.sleep(0.02)
        raise AssertionError("expected viser message not received")

    def wait_for_points(self, name: str = "/noise", *, timeout_s: float = 10.0, min_points: int = 1) -> dict[str, Any]:
        """The first update of point cloud ``name`` with at least ``min_points`` points (x y z float32)."""
        return self.wait_for(lambda m: m.get("type") == "SceneNodeUpdateMessage" and m.get("name") == name
                             and len(m.get("updates", {}).get("points", b"")) >= 3 * 4 * min_points,
                             timeout_s=timeout_s)

    def send_camera(self) -> None:
        """Send a camera pose as the browser does once its view is up: viser counts a client as
        connected (``on_client_connect``, ``get_clients``) only from its first camera message."""
        message = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 25.0),
                   "fov": 0.5, "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800,
                   "look_at": (0.0, 0.0, 0.0), "up_direction": (1.0, 0.0, 0.0)}
        self._ws.send(msgspec.msgpack.encode(message))

    def count(self) -> int:
        with self._lock:
            return len(self.messages)

    def close(self) -> None:
        self._ws.close()
        self._thread.join(timeout=5)
