"""``rainfall simulate PRESET.toml --out DIR``: simulate a rain facility session.

Writes a session directory (bags, ``disdrometer.csv``, ``session.toml``) that
``rainfall features DIR`` reads as is. Presets: ``sample_configs/sim_primary.toml`` (VLS-128,
the paper's primary sessions), ``sim_secondary.toml`` (VLP-32C, 15 to 300+ mm/h),
``sim_demo.toml`` (small, for CI and ``rainfall demo``).

Examples::

    rainfall simulate sample_configs/sim_demo.toml --out /tmp/demo-session
    rainfall simulate sample_configs/sim_primary.toml --out sessions/primary --seed 3
    rainfall simulate sample_configs/sim_demo.toml --out /tmp/s --rates 10,20,40 --segment-duration 120

The simulator as a sensor (Velodyne data packets, ``rainfall_core.live.simsensor``)::

    rainfall simulate sample_configs/sim_demo.toml --stream udp://127.0.0.1:2368 --realtime
    rainfall simulate sample_configs/sim_demo.toml --format pcap --out /tmp/pcap-session --segment-duration 5
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from rainfall_core.errors import ConfigError

#: ``rainfall simulate --help`` (plain words; every example makes what the next command reads).
DESCRIPTION = """\
Simulate a rain facility session: the lidar's recordings (bags, or Velodyne packet captures), a
disdrometer log and the session.toml manifest. rainfall inspect, features and serve read the
folder as it is.

Presets (in sample_configs/):
  sim_demo.toml       the demo: eight set points of 95 s, about half a minute, ~400 MB
  sim_primary.toml    the paper's primary sessions (VLS-128, 45 min of data), about 11 minutes
  sim_secondary.toml  the secondary sessions (VLP-32C, 15 to 300 mm/h)
  sim_pcap.toml       a short VLP-32C session, for Velodyne packet captures (--format pcap)

The expected size is printed before anything is written, with a warning when the segments are
too short for the ground truth to keep training and validation windows (each segment loses 10
disdrometer readings at each end to the ground-truth filter).

Examples:
  rainfall simulate sample_configs/sim_demo.toml --out /tmp/demo-session
  rainfall simulate sample_configs/sim_primary.toml --out sessions/primary --seed 3
  rainfall simulate sample_configs/sim_demo.toml --out /tmp/s --rates 10,20,40 --segment-duration 120
  then: rainfall inspect /tmp/demo-session; rainfall features /tmp/demo-session --out problem.npz

The simulator as a sensor (Velodyne data packets):
  rainfall simulate sample_configs/sim_demo.toml --stream udp://127.0.0.1:2368 --realtime
  rainfall simulate sample_configs/sim_pcap.toml --format pcap --out /tmp/pcap-session
  then: rainfall serve /tmp/pcap-session, or rainfall serve --live "pcap:FILE" --model MODEL
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("simulate", help="simulate a rain facility session (bags + disdrometer log + manifest)",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset", metavar="PRESET.toml", help="simulator preset (see sample_configs/sim_*.toml)")
    p.add_argument("--out", metavar="DIR", help="session folder to create (must not exist or be empty)")
    p.add_argument("--stream", metavar="udp://HOST:PORT", default=None,
                   help="send the frames as the sensor's data packets (Velodyne, or Ouster: add ?metadata=FILE.json, "
                        "the sensor's metadata the receiver needs) instead of writing a session")
    p.add_argument("--realtime", action="store_true", help="with --stream: pace the packets at the sensor's rate")
    p.add_argument("--segment-duration", metavar="S", type=str, default=None,
                   help="seconds of every constant-rate segment (overrides the preset)")
    p.add_argument("--rates", metavar="R1,R2,...", default=None,
                   help="rain rates in mm/h of the segments of every recording (overrides the preset)")
    p.add_argument("--seed", metavar="N", type=str, default=None, help="random seed (overrides the preset)")
    p.add_argument("--format", choices=("mcap", "sqlite3", "ros1", "pcap"), default=None,
                   help="bag format (default: the preset's, normally mcap); pcap: Velodyne packets, one .pcap "
                        "per recording")
    p.add_argument("--quiet", action="store_true", help="no size estimate or progress bar")
    p.set_defaults(func=run)


_Number = TypeVar("_Number", int, float)


def _number(text: str | None, option: str, kind: Callable[[str], _Number]) -> _Number | None:
    if text is None:
        return None
    try:
        value = kind(text)
    except ValueError:
        raise ConfigError(f"{option}: '{text}' is not {'an integer' if kind is int else 'a number'}") from None
    return value


def run(args: argparse.Namespace) -> int:
    from rainfall_core.fileio import check_output_dir
    from rainfall_core.simulation import load_preset, parse_rates, simulate_session

    if args.stream is None and args.out is None:
        raise ConfigError("simulate: give --out DIR (a session) or --stream udp://HOST:PORT (a live sensor)")
    if args.stream is not None and (args.out is not None or args.format is not None):
        raise ConfigError("simulate: --stream sends packets; it takes no --out or --format")
    if args.out is not None:
        check_output_dir(args.out, inputs=(args.preset,), force_option=None)  # before any work

    seed = _number(args.seed, "--seed", int)
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    duration = _number(args.segment_duration, "--segment-duration", float)
    rates = parse_rates(args.rates) if args.rates is not None else None
    preset = load_preset(args.preset)
    fmt = None if args.format == "pcap" else args.format
    preset = preset.with_overrides(segment_duration_s=duration, rates_mmh=rates, seed=seed, fmt=fmt)
    if args.stream is not None:
        return _stream(preset, args)
    usable = _preflight(preset, quiet=args.quiet)
    if args.format == "pcap":
        from rainfall_core.live.simsensor import write_pcap_session
        session = write_pcap_session(preset, Path(args.out), progress=not args.quiet)
    else:
        session = simulate_session(preset, Path(args.out), progress=not args.quiet,
                                   note=None if args.quiet else lambda line: print(f"rainfall simulate: {line}",
                                                                                   file=sys.stderr, flush=True))
    size = sum(f.stat().st_size for f in session.root.rglob("*") if f.is_file())
    n_seg = len(session.segments)
    print(f"wrote {session.root} ({size / 2**20:.1f} MB): {len(session.recordings)} recording(s), {n_seg} segment(s), "
          f"sensor {session.sensor}, format {args.format or preset.fmt}")
    if usable:
        print(f"next: rainfall inspect {session.root}; rainfall features {session.root} --out problem.npz",
              file=sys.stderr)
    else:  # a replay for the live mode, not a dataset
        print("this session has no training or validation windows (see the warnings above): rainfall features "
              "and serve refuse it; it can be replayed live (rainfall serve --live pcap:FILE or bag:DIR)",
              file=sys.stderr)
    return 0


def _preflight(preset, *, quiet: bool) -> bool:
    """Say before the long write what the session will give a dataset (its windows per split after
    the ground truth's trim, :func:`rainfall_core.simulation.preflight.planned_check`); warn when
    a split is empty. Returns whether both splits have windows."""
    from rainfall_core.errors import DataError
    from rainfall_core.simulation.preflight import planned_check

    try:
        check = planned_check(preset)
    except DataError as exc:
        print(f"rainfall simulate: warning: {exc}", file=sys.stderr, flush=True)
        return False
    for warning in check.warnings:
        print(f"rainfall simulate: warning: {warning}", file=sys.stderr, flush=True)
    w = check.windows
    if not quiet:
        print(f"rainfall simulate: the session will give {w['train']} training and {w['val']} validation windows "
              f"of {check.duration_s:g} s", file=sys.stderr, flush=True)
    return bool(w["train"] and w["val"])


def _stream(preset, args: argparse.Namespace) -> int:
    import time

    from rainfall_core.live.simsensor import (
        is_ouster,
        parse_udp_target,
        sensor_frames,
        sensor_metadata,
        sensor_model_name,
        stream_udp,
    )

    host, port, position_port, metadata = parse_udp_target(args.stream)
    if is_ouster(preset.sensor):
        from rainfall_core.fileio import check_output_file
        from rainfall_core.io.ouster_pcap import write_metadata_file
        if metadata is None:
            raise ConfigError(f"--stream: an Ouster sensor's receiver needs its metadata: add ?metadata=FILE.json "
                              f"(written now; then ouster://HOST?lidar_port={port}&metadata=FILE.json)")
        write_metadata_file(check_output_file(metadata, force=True, option="--stream metadata="),
                            sensor_metadata(preset.sensor))
    elif metadata is not None:
        raise ConfigError("--stream: metadata= is for a simulated Ouster sensor")
    if not args.quiet:
        print(f"rainfall simulate: streaming {sensor_model_name(preset.sensor)} packets ({preset.sensor.return_mode} "
              f"return) to {host}:{port}{' in real time' if args.realtime else ''}; Ctrl-C stops", file=sys.stderr,
              flush=True)
    # The session clock starts now, so the packets' timestamps are the wall clock's.
    frames = sensor_frames(preset, start_time_s=time.time())
    try:
        stats = stream_udp(frames, preset.sensor, host, port, realtime=args.realtime, position_port=position_port)
    except KeyboardInterrupt:
        print("rainfall simulate: stopped", file=sys.stderr)
        return 130
    print(f"sent {stats.frames} frames, {stats.packets} packets ({stats.bytes / 2**20:.1f} MB) to {host}:{port}")
    return 0
