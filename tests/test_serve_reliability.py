"""`rainfall serve`'s sockets, start-up refusals and server logs (issue 22): every accepted
connection has Nagle off, a bad model or a bad --exit-after is refused before serving, and
malformed or unlucky requests leave one line in the log, not a traceback."""

from __future__ import annotations

import contextlib
import gc
import os
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
from cliutil import one_line_error
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient
from helpers import free_port

from app.cli import main
from app.ports import listen
from app.server import create_app
from app.server.builds import answer_when_built
from app.state import InspectorState, UnknownIdError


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
    sock = listen("127.0.0.1", port, "--port")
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


def test_a_build_that_fails_after_a_202_leaves_no_traceback_in_the_log(caplog) -> None:
    """A frame index out of range asked while the frames build: 202 while building, then the 404
    of the failed build; nothing in the server log (it logged "Future exception was never
    retrieved" with a traceback, once per 202 answered)."""
    state = InspectorState(())
    app = create_app(state, build_wait_s=0.05)
    release = threading.Event()

    @app.get("/test/frame/{index}")
    async def frame(request: Request, index: int):
        def build():
            release.wait(10)  # the frames are being built
            raise UnknownIdError(f"recording 'r' has frames 0..9, not {index}")

        return await answer_when_built(request, state, ("frame", index), "noise frames", build)

    try:
        with caplog.at_level("ERROR"), TestClient(app) as client:
            assert [client.get("/test/frame/99").status_code for _ in range(3)] == [202, 202, 202]
            release.set()
            deadline = time.monotonic() + 10
            while (r := client.get("/test/frame/99")).status_code == 202 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert r.status_code == 404 and "not 99" in r.json()["detail"]
            gc.collect()  # an unretrieved exception is logged when its future is collected
            time.sleep(0.2)
            gc.collect()
    finally:
        state.close()
    logged = [r for r in caplog.records if "never retrieved" in r.getMessage() or r.exc_info]
    assert logged == [], [r.getMessage() for r in logged]


@pytest.fixture(scope="module")
def small_session(tmp_path_factory) -> Path:
    """A small synthetic session: serve prepares its features in a second or two."""
    from synthetic_session import Spec, write_session

    return write_session(tmp_path_factory.mktemp("serve") / "s", Spec(rates_mmh=(10.0, 40.0), segment_s=30.0)).root


def _model_for(session: Path, path: Path) -> Path:
    """A model with the session's feature columns (fitted on made-up windows: serving it is what counts)."""
    import numpy as np

    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.model import ModelConfig, save_model

    names = DatasetConfig.load(session).feature_names
    rng = np.random.default_rng(0)
    y = rng.uniform(1.0, 60.0, 200)
    X = np.column_stack([y * (k + 1) + rng.normal(0, 1, 200) for k in range(len(names))])
    save_model(ModelConfig().build().fit(X, y, feature_names=list(names)), path)
    return path


@pytest.fixture(scope="module")
def model_file(small_session, tmp_path_factory) -> Path:
    return _model_for(small_session, tmp_path_factory.mktemp("models") / "given.rfm")


def _serve_argv(session: Path, model: Path | None, *extra: str) -> list[str]:
    return ["serve", str(session), *(["--model", str(model)] if model else []), "--port", str(free_port()),
            "--viser-port", str(free_port()), *extra]


def test_serve_refuses_a_damaged_or_unsupported_model_before_serving(small_session, model_file, tmp_path, capsys,
                                                                     monkeypatch) -> None:
    """It printed "start-up failed", served without a model and exited 0 at --exit-after."""
    import rainfall_core.model.modelfile as modelfile
    from rainfall_core.model import load_model, save_model

    damaged = tmp_path / "damaged.rfm"
    data = bytearray(model_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    line = one_line_error(capsys, _serve_argv(small_session, damaged, "--exit-after", "1"))
    assert str(damaged) in line and "corrupted" in line
    newer = tmp_path / "v2.rfm"
    model = load_model(model_file)
    monkeypatch.setattr(modelfile, "FORMAT_VERSION", 2)  # a model file from a later build
    save_model(model, newer)
    monkeypatch.undo()
    line = one_line_error(capsys, _serve_argv(small_session, newer, "--exit-after", "1"))
    assert str(newer) in line and "unsupported model file version 2" in line
    # the model stored with a session is read the same way, with what to do about it
    stored = small_session / "model.rfm"
    stored.write_bytes(damaged.read_bytes())
    try:
        line = one_line_error(capsys, _serve_argv(small_session, None, "--exit-after", "1"))
    finally:
        stored.unlink()
    assert str(stored) in line and "to train the default model again" in line


@pytest.mark.parametrize("value", ["nan", "-5"])
def test_exit_after_must_be_a_finite_number_of_seconds(small_session, model_file, capsys, value) -> None:
    line = one_line_error(capsys, _serve_argv(small_session, model_file, f"--exit-after={value}"))
    assert "--exit-after must be a finite number of seconds >= 0" in line and value in line


def test_a_malformed_3d_view_message_is_one_line_in_the_log(small_session, model_file, capfd) -> None:
    """It was logged as "connection handler failed" with viser's traceback, once per message."""
    import msgspec
    import viser
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    argv = _serve_argv(small_session, model_file, "--exit-after", "6")
    viser_port = int(argv[argv.index("--viser-port") + 1])
    sent: list[int] = []

    def garbage() -> None:
        deadline = time.monotonic() + 30
        for payload in (b"\x00not msgpack", msgspec.msgpack.encode({"type": "NoSuchMessage"}), "text, not binary"):
            while time.monotonic() < deadline:
                try:
                    ws = connect(f"ws://127.0.0.1:{viser_port}", open_timeout=2,
                                 subprotocols=[Subprotocol(f"viser-v{viser.__version__}")])
                    break
                except OSError:
                    time.sleep(0.2)
            else:
                return
            ws.send(payload)
            time.sleep(0.3)
            with contextlib.suppress(Exception):
                ws.close()
            sent.append(1)

    thread = threading.Thread(target=garbage, daemon=True)
    thread.start()
    assert main(argv) == 0
    thread.join(10)
    assert len(sent) == 3
    # The views run in their own process (app.view_process): its log lines reach the service's stderr.
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "malformed" in ln or "connection handler" in ln]
    assert len(lines) == 3 and all(ln.startswith("3D view: closed a client connection that sent a malformed "
                                                 "message (") for ln in lines), lines
    assert "Traceback" not in err


def test_sigterm_while_features_build_ends_serve_at_once(sim_session_dir, tmp_path) -> None:
    """Stopping the service does not wait for the feature build running in its worker process
    (it waited the whole build out: minutes on a long session); nothing half-built is cached."""
    import os
    import signal
    import subprocess
    import sys

    model = _model_for(sim_session_dir, tmp_path / "m.rfm")
    cache = tmp_path / "cache"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *_serve_argv(sim_session_dir, model)], cwd=root,
                            env=dict(os.environ, PYTHONPATH=str(root), LIDAR_RAINFALL_CACHE=str(cache)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # the model is in place, its features are building in the worker
            if "building its features in the background" in line:
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["rainfall serve: interrupted"], err
    assert not any((cache / "frames").glob("*.npz"))  # the build was stopped, not finished


def _descendants(pid: int) -> dict[int, int]:
    """Process id -> niceness of every live descendant of ``pid`` (read from /proc)."""
    parents: dict[int, int] = {}
    nice: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if fields[0] != "Z":  # a zombie has ended already (its parent has not reaped it yet)
                parents[int(entry)], nice[int(entry)] = int(fields[1]), int(fields[16])
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        for child, parent in parents.items():
            if parent == p and child not in out:
                out[child] = nice[child]
                todo.append(child)
    return out


@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_the_3d_views_process_is_niced_and_ends_with_serve(small_session, model_file, how) -> None:
    """serve's 3D views run in a lower-priority process of their own, which ends with serve however
    serve ends: SIGTERM (exit 130, no traceback) or SIGKILL (it notices its parent is gone)."""
    from helpers import start_cli, stop_cli, wait_port, wait_until

    from rainfall_core.workers import BACKGROUND_NICE

    argv = _serve_argv(small_session, model_file)
    proc = start_cli(argv)
    try:
        wait_port(proc, int(argv[argv.index("--viser-port") + 1]), timeout_s=120)
        niced = wait_until(lambda: [p for p, n in _descendants(proc.pid).items() if n >= BACKGROUND_NICE], 30,
                           "the niced 3D views' process")
    finally:
        if how == "SIGTERM":
            err = stop_cli(proc, exit_code=130)  # no traceback
        else:
            proc.kill()
            err = proc.communicate(timeout=30)[1]
    wait_until(lambda: not any(_alive(p) for p in niced), 20, "the end of the 3D views' process")
    # wait_port's connect-and-hang-up on the viser port (a port check) is one line, not a traceback
    assert "3D view: a connection ended without a WebSocket handshake (EOFError" in err, err[-2000:]
    assert "Traceback" not in err, err[-3000:]


def _alive(pid: int) -> bool:
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"
