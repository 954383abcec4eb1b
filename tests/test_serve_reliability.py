"""`rainfall serve`'s sockets, start-up refusals and server logs (issue 22): every accepted
connection has Nagle off, a bad model or a bad --exit-after is refused before serving, and
malformed or unlucky requests leave one line in the log, not a traceback."""

from __future__ import annotations

import socket
import threading
import time

import httpx
from fastapi import FastAPI
from netutil import free_port


def test_every_accepted_connection_of_the_server_has_nagle_off(monkeypatch) -> None:
    """serve binds the API socket itself (a taken port is a one-line error); the connections uvicorn
    accepts on it must have TCP_NODELAY, or each keep-alive response waits ~40 ms for the client's
    delayed ACK. (How long requests take is benchmarks/bench_server.py's business, not a test's.)"""
    import uvicorn

    import app.commands.serve as serve

    servers: list[uvicorn.Server] = []

    class Recording(uvicorn.Server):
        def __init__(self, config: uvicorn.Config) -> None:
            super().__init__(config)
            servers.append(self)

    monkeypatch.setattr(uvicorn, "Server", Recording)
    app = FastAPI()
    seen: list[int] = []

    @app.get("/ping")
    def ping() -> dict:
        for protocol in list(servers[0].server_state.connections):
            sock = protocol.transport.get_extra_info("socket")
            seen.append(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
        return {"ok": True}

    port = free_port()
    sock = serve._listen("127.0.0.1", port, "--port")
    thread = threading.Thread(target=serve._run_uvicorn, args=(app, sock), daemon=True,
                              kwargs={"host": "127.0.0.1", "port": port, "viser_port": free_port(),
                                      "page": ("page:", "/"), "exit_after_s": 30.0})
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not (servers and servers[0].started) and time.monotonic() < deadline:
            time.sleep(0.05)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:  # one keep-alive connection
            for _ in range(3):
                assert client.get("/ping").status_code == 200
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:  # and a second one
            assert client.get("/ping").status_code == 200
    finally:
        if servers:
            servers[0].should_exit = True
        thread.join(10)
        sock.close()
    assert len(seen) >= 4 and all(v != 0 for v in seen), seen
