"""``rainfall serve SESSION``: the inspector (FastAPI page + API, and the viser 3D view in a
lower-priority process of its own: :mod:`app.view_process`).

Without ``--model`` the model stored with the session (``SESSION/model.rfm``) is used; if there is
none, the default model (depth 2, the paper's primary thresholds) is trained from the session's
features and stored there for the next start. The page and the 3D view answer at once: features
and the model are prepared in the background, with progress on the page, in the view and on
stderr; requests needing the model answer 503 with that progress until it is ready.

Live facility mode (``--live SOURCE``, see ``rainfall_core.live.sources``) follows a sensor
stream instead: the page at ``/live`` and the 3D view show the estimate as it comes::

    rainfall serve --live "velodyne://127.0.0.1:2368?model=VLS-128" --model model.rfm
    rainfall serve SESSION --live "pcap:run.pcap?rate=fast" --disdrometer serial:/dev/ttyUSB0 --record /data/demo-1
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import threading
import time
from pathlib import Path

from app.ports import listen
from rainfall_core.errors import ConfigError
from rainfall_core.live.runner import DEFAULT_RING_S

DEFAULT_HOST = "127.0.0.1"


#: ``rainfall serve --help`` (plain words).
DESCRIPTION = """\
Serve the inspector of a session: the web page with its API and the 3D view (in a process of its
own at a lower priority), on this machine only unless --host says otherwise.

Without --model the model stored with the session (SESSION/model.rfm) is used; if there is none,
the default model (depth 2, the paper's thresholds 20, 10, 40 mm/h) is trained from the
session's features and stored there for the next start. The page and the 3D view answer at
once; the features and the model are prepared behind them, with their progress on the page, in
the view and here.

With --live SOURCE the inspector follows a sensor stream instead (the /live page and the 3D
view show each estimate as it comes).

Examples:
  rainfall serve SESSION_DIR                         then open http://localhost:8000/
  rainfall serve SESSION_DIR --model tuned.rfm --host 0.0.0.0
  rainfall serve --live "velodyne://127.0.0.1:2368?model=VLS-128" --model model.rfm
  rainfall serve SESSION_DIR --live "pcap:run.pcap?rate=fast" --disdrometer serial:/dev/ttyUSB0 --record /data/demo-1
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("serve", help="serve the inspector (web page, API, 3D view) for a session",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", metavar="SESSION", nargs="?", default=None,
                   help="session directory (holds session.toml); optional with --live and --model")
    add_server_options(p)
    p.add_argument("--model", metavar="MODEL", help="model file (.rfm) to serve instead of the session's")
    add_live_options(p)
    p.set_defaults(func=run)


def add_live_options(p: argparse.ArgumentParser) -> None:
    """The live options of ``serve`` (``demo --live`` sets them itself)."""
    g = p.add_argument_group("live facility mode")
    g.add_argument("--live", metavar="SOURCE", default=None,
                   help='follow a stream: "velodyne://HOST:PORT?model=VLS-128|VLP-32C", '
                        '"ouster://HOST?lidar_port=7502&metadata=FILE.json", "pcap:FILE[?rate=fast]" (Velodyne, or '
                        'Ouster with FILE.json beside it), "bag:PATH"')
    g.add_argument("--disdrometer", metavar="SRC", default=None,
                   help="live ground truth: serial:PORT[?baud=19200], tcp://HOST:PORT (Parsivel2 telegrams), "
                        "telegrams:FILE, csv:FILE")
    g.add_argument("--record", metavar="DIR", default=None,
                   help="write the run as a session directory (MCAP + disdrometer CSV + session.toml)")
    from rainfall_core.live.stream import ONLINE_NOISE_MODES
    g.add_argument("--noise", choices=ONLINE_NOISE_MODES, default=None,
                   help="noise extraction on the stream (default: background for packets, the model's for bags)")
    g.add_argument("--ring-minutes", type=float, default=DEFAULT_RING_S / 60.0, metavar="MIN",
                   help=f"minutes of the stream kept to scrub back (default {DEFAULT_RING_S / 60.0:g})")


def add_server_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``serve`` and ``demo``."""
    p.add_argument("--port", type=int, default=8000, help="port of the web page and API (default 8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="port of the viser 3D view (default 8080)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 exposes it)")
    p.add_argument("--exit-after", type=float, default=None, metavar="SECONDS",
                   help="stop the servers after this many seconds (for scripted checks)")
    p.add_argument("--foxglove", nargs="?", const="8765", default=None, metavar="[HOST:]PORT",
                   help="also publish the noise cloud, boxes and estimates on a Foxglove WebSocket (default "
                        "127.0.0.1:8765; HOST 0.0.0.0 exposes it); with a SESSION the inspector's time cursor "
                        "drives it")


def check_ports(*, host: str, port: int, viser_port: int, foxglove: str | None = None,
                exit_after_s: float | None = None) -> tuple[str, int] | None:
    """Refuse at once (before any long preparation) ports that are taken or out of range, and an
    ``--exit-after`` that is not a finite number of seconds >= 0.

    Returns the ``--foxglove`` address (host, port) when one is given."""
    if exit_after_s is not None and not (math.isfinite(exit_after_s) and exit_after_s >= 0):
        raise ConfigError(f"--exit-after must be a finite number of seconds >= 0, got {exit_after_s:g}")
    if port == viser_port:
        raise ConfigError(f"--port and --viser-port must differ (both {port})")
    _check_port(host, port, "--port")
    _check_port(host, viser_port, "--viser-port")
    if foxglove is None:
        return None
    from app.foxglove.publisher import parse_address

    fox = parse_address(foxglove)
    if fox[1] in (port, viser_port):
        raise ConfigError(f"--foxglove port {fox[1]} is also --port or --viser-port; choose another")
    _check_port(fox[0], fox[1], "--foxglove")
    return fox


def _check_port(host: str, port: int, option: str) -> None:
    listen(host, port, option).close()


def prepare_state(session_dir: str | Path, *, model_path: str | Path | None = None, progress: bool = True):
    """Load the session and a model into a fresh :class:`app.state.InspectorState`.

    The model is ``model_path``, else the session's ``model.rfm``, else the default model trained
    now (and saved as the session's ``model.rfm`` when the folder is writable).
    Returns ``(state, model_entry)``.
    """
    from app.state import SESSION_MODEL_NAME, InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig, read_model_metadata, save_model

    session = load_session(session_dir)
    state = InspectorState([session], progress=progress)
    sid = state.session_ids[0]
    stored = session.root / SESSION_MODEL_NAME
    path = Path(model_path) if model_path is not None else (stored if stored.is_file() else None)
    if path is not None:
        if not path.is_file():
            raise ConfigError(f"{path}: model file not found")
        settings = state.settings_from_model_extra(sid, read_model_metadata(path).get("extra", {}))
        _log(f"building features ({_describe(settings)})")
        state.problem(settings)  # before registering: the entry is evaluated on it
        entry = state.add_model_file(path, session_id=sid, name=path.name, activate=True)
        _log(f"model {path} (depth {entry.model.depth}, thresholds {list(entry.model.thresholds_)})")
        return state, entry
    settings = state.default_settings(sid)
    config = ModelConfig()  # the paper's primary settings
    _log(f"no model stored with the session: training the default model (depth {config.depth}, thresholds "
         f"{list(config.tree_thresholds)}) on {_describe(settings)}")
    entry = state.train(config, settings, name="default", progress=_stage_printer(), activate=True)
    try:
        save_model(entry.model, stored, extra={"dataset": state.dataset_extra(entry), "source": "rainfall serve"})
        _log(f"stored the model as {stored}")
    except OSError as exc:
        _log(f"could not store the model in the session folder ({exc.strerror}); it is used for this run only")
    return state, entry


def _describe(settings) -> str:
    return f"crop box {settings.crop_size_m:g} m, {settings.duration_s:g} s windows, noise '{settings.noise}'"


def _log(message: str) -> None:
    print(f"rainfall: {message}", file=sys.stderr, flush=True)


def _stage_printer():
    """A progress callback for training: a tqdm bar on stderr, opened once the features are built
    (the feature pipeline draws its own bars before that)."""
    from tqdm import tqdm

    bar = None

    def report(fraction: float, stage: str) -> None:
        nonlocal bar
        if bar is None:
            if stage == "building features":
                return
            bar = tqdm(total=100, desc="training", unit="%", file=sys.stderr, leave=False)
        bar.set_postfix_str(stage[:40], refresh=False)
        bar.n = int(round(100 * fraction))
        bar.refresh()
        if fraction >= 1.0:
            bar.close()

    return report


def _run_uvicorn(app, sock: socket.socket, *, host: str, port: int, viser_port: int, page: tuple[str, str],
                 exit_after_s: float | None) -> None:
    """Serve ``app`` on the bound ``sock`` until interrupted (or ``exit_after_s``), after printing
    the addresses (``page``: its label and path) and, off loopback, that others can reach it."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False))
    shown = "localhost" if host in ("127.0.0.1", "0.0.0.0", "::") else host
    print(f"{page[0]:<16} http://{shown}:{port}{page[1]}", flush=True)
    print(f"3D view (viser): http://{shown}:{viser_port}/", flush=True)
    print(f"API docs:        http://{shown}:{port}/docs", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        _log(f"listening on {host}: reachable from other machines")
    if exit_after_s is not None:
        def stop_later() -> None:
            time.sleep(max(0.0, exit_after_s))
            server.should_exit = True

        threading.Thread(target=stop_later, daemon=True).start()
    server.run(sockets=[sock])


def serve_state(state, *, host: str, port: int, viser_port: int, exit_after_s: float | None = None,
                startup=None, foxglove: str | None = None, viewer_options: dict | None = None) -> int:
    """Run the 3D views and uvicorn over ``state`` until interrupted (or ``exit_after_s``).

    The views are served from their own lower-priority process (:class:`app.view_process.
    ViewProcess`: the API answers at once however many browsers watch); this process answers
    the API. ``startup``: the background preparation (:func:`app.startup.start_in_background`)
    the page and the view report on; None for a state prepared already. ``foxglove``:
    ``[HOST:]PORT`` of a Foxglove WebSocket that the inspector's time cursor drives
    (:mod:`app.foxglove.playback`, run with the views). ``viewer_options``: further keywords of
    :class:`app.viewer.InspectorViewer` (e.g. ``start_playing``)."""

    from app.server import create_app
    from app.view_process import ViewProcess
    from rainfall_core.workers import one_blas_thread

    one_blas_thread()  # a service process too (see there)
    fox = check_ports(host=host, port=port, viser_port=viser_port, foxglove=foxglove)
    # The API socket is bound here and handed to uvicorn: a port taken since the check above
    # is the usual one-line error (exit 2), not a uvicorn log line, exit 3 and URLs that do not work.
    sock = listen(host, port, "--port")
    views = None
    try:
        # From here on, feature builds for a new crop box run in a low-priority worker process.
        state.isolate_builds()
        views = ViewProcess(state, host=host, port=viser_port, startup=startup, foxglove=fox,
                            viewer_options=viewer_options)
        app = create_app(state, viser_port=views.port, startup=startup, viewer=views)
        if views.foxglove_url is not None:
            print(f"Foxglove:        {views.foxglove_url} (Open connection -> Foxglove WebSocket)", flush=True)
        _run_uvicorn(app, sock, host=host, port=port, viser_port=views.port, page=("inspector page:", "/"),
                     exit_after_s=exit_after_s)
    finally:
        sock.close()
        if views is not None:
            views.stop()
        if startup is not None:
            startup.stopping = True
        state.close(abandon_builds=True)  # a build still running would only delay the exit
    return 0


def run(args: argparse.Namespace) -> int:
    if args.live is not None:
        return run_live(args)
    if args.session is None:
        raise ConfigError("serve: give a SESSION directory (or --live SOURCE with --model)")
    for opt in ("disdrometer", "record", "noise"):
        if getattr(args, opt) is not None:
            raise ConfigError(f"--{opt} works with --live only")

    from app.startup import start_in_background

    check_ports(host=args.host, port=args.port, viser_port=args.viser_port, foxglove=args.foxglove,
                exit_after_s=args.exit_after)
    state, startup = start_in_background(args.session, model_path=args.model)
    return serve_state(state, host=args.host, port=args.port, viser_port=args.viser_port,
                       exit_after_s=args.exit_after, startup=startup, foxglove=args.foxglove)


def run_live(args: argparse.Namespace, *, before_serving=None) -> int:
    """``serve --live``: the live service, its page and 3D view (and the session's API if one is
    given). ``before_serving(service)`` runs once the stream is listening (``demo --live`` starts
    its simulator there)."""
    from app.live.service import LiveService, load_live_model
    from app.state import InspectorState

    fox = check_ports(host=args.host, port=args.port, viser_port=args.viser_port,
                      foxglove=getattr(args, "foxglove", None), exit_after_s=args.exit_after)
    if not 0 < args.ring_minutes <= 60:
        raise ConfigError(f"--ring-minutes must be within 0..60, got {args.ring_minutes:g}")
    vehicle = getattr(args, "vehicle", None)  # demo --live: the simulated car
    if args.session is not None:
        state, _ = prepare_state(args.session, model_path=args.model)  # trains and stores a model if none
        vehicle = state.session(state.session_ids[0]).vehicle if vehicle is None else vehicle
    else:
        state = InspectorState(())
    try:
        model, extra, name = load_live_model(args.model, args.session)
        service = LiveService(args.live, model, extra, model_name=name, noise=args.noise,
                              disdrometer=args.disdrometer, record_dir=args.record, ring_s=60.0 * args.ring_minutes,
                              vehicle=vehicle)
    except BaseException:
        state.close()
        raise
    return serve_live(service, state, host=args.host, port=args.port, viser_port=args.viser_port,
                      exit_after_s=args.exit_after, before_serving=before_serving, foxglove=fox)


def serve_live(service, state, *, host: str, port: int, viser_port: int, exit_after_s: float | None = None,
               before_serving=None, foxglove: tuple[str, int] | None = None) -> int:
    """Run the live service with uvicorn (API + ``/live``) and the live viser view (and, with
    ``foxglove`` (host, port), the stream on a Foxglove WebSocket: :mod:`app.foxglove.live`)."""

    from app.live.viewer import LiveViewer
    from app.server import create_app
    from app.server.routers import live as live_router
    from app.viser_clients import quiet_malformed_messages
    from rainfall_core.workers import one_blas_thread

    one_blas_thread()  # a service process too (see there)
    quiet_malformed_messages()
    sock = listen(host, port, "--port")
    viewer = fox = None
    try:
        viewer = LiveViewer(service, host=host, port=viser_port, cutoff=lambda: state.cutoff)
        app = create_app(state, viser_port=viewer.port)
        live_router.attach(app, service)
        if foxglove is not None:
            from app.foxglove.live import LiveFoxglove
            from app.foxglove.publisher import FoxglovePublisher

            fox = LiveFoxglove(service, FoxglovePublisher(*foxglove))
            print(f"Foxglove:        {fox.publisher.url} (Open connection -> Foxglove WebSocket)", flush=True)
        service.start()
        if fox is not None:
            fox.start()
        if before_serving is not None:
            before_serving(service)
        _run_uvicorn(app, sock, host=host, port=port, viser_port=viewer.port, page=("live page:", "/live"),
                     exit_after_s=exit_after_s)
    finally:
        sock.close()
        if fox is not None:
            fox.stop()
            fox.publisher.stop()
        service.stop()
        if viewer is not None:
            viewer.stop()
        state.close(abandon_builds=True)
    return 0
