"""Listening sockets of the servers (the API, the 3D view, Foxglove): bound and checked before any
long work, so a taken port is one line naming its option."""

from __future__ import annotations

import socket

from rainfall_core.errors import ConfigError


def listen(host: str, port: int, option: str) -> socket.socket:
    """A socket bound to ``host:port`` and listening (ConfigError naming ``option`` if it cannot be).

    Made with ``proto=IPPROTO_TCP``: accepted connections inherit the listener's proto, and asyncio
    turns Nagle's algorithm off (TCP_NODELAY) only on sockets whose proto says TCP. With proto 0 every
    keep-alive response waited for the client's delayed ACK (~40 ms per request on Linux)."""
    if not 1 <= port <= 65535:
        raise ConfigError(f"{option} must be within 1..65535, got {port}")
    s = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does: TIME_WAIT is no conflict
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # Linux hands it on to accepted sockets too
        s.bind((host, port))
        s.listen(2048)
    except OSError as exc:
        s.close()
        raise ConfigError(f"cannot listen on {host}:{port} ({exc.strerror}); choose another {option}") from None
    return s
