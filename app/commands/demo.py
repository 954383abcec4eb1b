"""``rainfall demo``: simulate the demo session, build its features, train the default model, serve.

Runs offline on a fresh machine. The simulated session is kept in the project's cache with the
experiments' simulated sessions (:mod:`rainfall_core.simulation.cache`: ``<cache>/sessions/``,
the cache being ``$LIDAR_RAINFALL_CACHE``, else ``$XDG_CACHE_HOME/lidar-rainfall``, else
``~/.cache/lidar-rainfall``) and reused on the next run once it is complete; ``--fresh``
simulates it again. ``--no-serve`` stops after preparing (session, features, model); otherwise
the inspector is served at once and the features and model are prepared in the background
(progress on the page and in the view). ``--exit-after SECONDS`` serves for that long: both are
for scripted checks.

``--live``: the simulator streams the demo preset as VLS-128 packets over loopback
(``--udp-port``) and the inspector follows the stream (``/live`` page, 3D view), see
``app.live.demo``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.commands.serve import add_server_options, check_ports, prepare_state, serve_state
from rainfall_core.errors import ConfigError
from rainfall_core.live.runner import DEFAULT_RING_S

DEMO_PRESET = "sim_demo.toml"
#: ``rainfall demo --help`` (plain words).
DESCRIPTION = """\
Simulate the demo session, build its features, train the default model and serve the inspector
(the web page and the 3D view). Works offline on a fresh machine.

The simulated session is kept in the project's cache folder (sessions/ in $LIDAR_RAINFALL_CACHE,
else $XDG_CACHE_HOME/lidar-rainfall, else ~/.cache/lidar-rainfall) and reused on the next run;
--fresh simulates it again. The page and the view answer at once; the features and the model
are prepared behind them, with their progress on the page and in the view.

Examples:
  rainfall demo                          then open http://localhost:8000/
  rainfall demo --no-serve               prepare session, features and model, then stop
  rainfall demo --exit-after 60          serve for a minute (scripted checks)
  rainfall demo --live                   the simulator as a Velodyne sensor, followed live at /live
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="simulate a demo session, train the default model and serve the inspector",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_server_options(p)
    p.add_argument("--cache-dir", metavar="DIR",
                   help="where the demo session is kept (default: <cache>/sessions, the cache being "
                        "$LIDAR_RAINFALL_CACHE or ~/.cache/lidar-rainfall)")
    p.add_argument("--preset", metavar="TOML", help=f"simulator preset (default: sample_configs/{DEMO_PRESET})")
    p.add_argument("--fresh", action="store_true", help="simulate the session again even if it is cached")
    p.add_argument("--no-serve", action="store_true", help="prepare session, features and model, then exit")
    p.add_argument("--live", action="store_true",
                   help="stream the simulator as a Velodyne sensor over loopback and follow it live")
    p.add_argument("--udp-port", type=int, default=2368, help="with --live: the packets' UDP port (default 2368; "
                   "position packets go to the next port)")
    p.set_defaults(func=run)


def demo_preset_path() -> Path:
    """The demo preset: the source tree's ``sample_configs/`` (checkout, editable install), or the
    copy installed under ``<prefix>/share/lidar-rainfall/sample_configs`` or shipped with the simulator."""
    here = Path(__file__).resolve()
    candidates = [here.parents[2] / "sample_configs" / DEMO_PRESET,
                  Path(sys.prefix) / "share" / "lidar-rainfall" / "sample_configs" / DEMO_PRESET]
    try:
        import rainfall_core.simulation as sim

        candidates.append(Path(sim.__file__).resolve().parent / "presets" / DEMO_PRESET)
    except ImportError:
        pass
    for c in candidates:
        if c.is_file():
            return c
    raise ConfigError(f"demo preset {DEMO_PRESET} not found; looked in: " + ", ".join(str(c) for c in candidates)
                      + " (give --preset)")


def ensure_demo_session(cache_dir: Path | None, preset_path: Path, *, fresh: bool = False) -> Path:
    """The cached demo session folder (:func:`rainfall_core.simulation.cache.simulated_session`,
    ``cache_dir`` None: the project's sessions cache), simulated now if missing, incomplete,
    stale or ``fresh``."""
    from rainfall_core.simulation.cache import simulated_session

    folder, _reused = simulated_session(preset_path, cache_dir=cache_dir, fresh=fresh, progress=True,
                                        note=lambda line: print(f"rainfall: demo: {line}", file=sys.stderr))
    return folder


def run(args: argparse.Namespace) -> int:
    cache_dir = Path(args.cache_dir) if args.cache_dir else None
    preset = Path(args.preset) if args.preset else demo_preset_path()
    if not preset.is_file():
        raise ConfigError(f"{preset}: preset file not found")
    if not args.no_serve:
        check_ports(host=args.host, port=args.port, viser_port=args.viser_port, foxglove=args.foxglove,
                    exit_after_s=args.exit_after)
    session_dir = ensure_demo_session(cache_dir, preset, fresh=args.fresh)
    if args.live:
        return _run_live(args, session_dir, preset)
    if not args.no_serve:  # the page and the view answer at once; features and model follow
        from app.startup import start_in_background

        state, startup = start_in_background(session_dir)
        return serve_state(state, host=args.host, port=args.port, viser_port=args.viser_port,
                           exit_after_s=args.exit_after, startup=startup, foxglove=args.foxglove)
    state, entry = prepare_state(session_dir)
    val = ((entry.metrics or {}).get("val") or {}).get("metrics", {})
    if val.get("rmse") is not None:
        print(f"rainfall: model {entry.id}: validation RMSE {val['rmse']:.2f} mm/h", file=sys.stderr)
    print(f"demo session ready: {session_dir}")
    state.close()
    return 0


def _run_live(args: argparse.Namespace, session_dir: Path, preset: Path) -> int:
    import threading

    from app.commands.serve import run_live
    from app.live.demo import SimulatedParsivel, ensure_live_model, start_simulator
    from rainfall_core.io.session import load_session

    model = ensure_live_model(session_dir)
    if args.no_serve:
        print(f"demo session and live model ready: {model}")
        return 0
    from rainfall_core.io.velodyne import format_for_sensor
    from rainfall_core.live.simsensor import is_ouster, sensor_metadata
    from rainfall_core.simulation import load_preset

    udp, pos = args.udp_port, args.udp_port + 1
    sensor = load_preset(preset).sensor  # the preset's sensor (the demo's: VLS-128)
    if is_ouster(sensor):  # its metadata JSON, as the sensor would serve it
        from rainfall_core.io.ouster_pcap import write_metadata_file
        meta_file = write_metadata_file(session_dir / f"{sensor.name}-metadata.json", sensor_metadata(sensor))
        source = f"ouster://127.0.0.1?lidar_port={udp}&metadata={meta_file}"
    else:
        model_name = format_for_sensor(sensor).model
        source = f"velodyne://127.0.0.1:{udp}?model={model_name}&calibration=simulator&position_port={pos}"
    stop = threading.Event()
    parsivel = SimulatedParsivel()
    live_args = argparse.Namespace(session=None, model=str(model), live=source, disdrometer=parsivel, record=None,
                                   noise=None, ring_minutes=DEFAULT_RING_S / 60.0, host=args.host, port=args.port,
                                   viser_port=args.viser_port, exit_after=args.exit_after, foxglove=args.foxglove,
                                   vehicle=load_session(session_dir).vehicle)
    try:
        return run_live(live_args, before_serving=lambda _svc: start_simulator(preset, "127.0.0.1", udp, pos, stop,
                                                                              disdrometer=parsivel))
    finally:
        stop.set()
