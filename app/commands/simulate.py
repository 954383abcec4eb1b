"""``rainfall simulate PRESET.toml --out DIR``: simulate a rain facility session.

Writes a session directory (bags, ``disdrometer.csv``, ``session.toml``) that
``rainfall features DIR`` reads as is. Presets: ``sample_configs/sim_primary.toml`` (VLS-128,
the paper's primary sessions), ``sim_secondary.toml`` (VLP-32C, 15 to 300+ mm/h),
``sim_demo.toml`` (small, for CI and ``rainfall demo``).

Examples::

    rainfall simulate sample_configs/sim_demo.toml --out /tmp/demo-session
    rainfall simulate sample_configs/sim_primary.toml --out sessions/primary --seed 3
    rainfall simulate sample_configs/sim_demo.toml --out /tmp/s --rates 10,20,40 --segment-duration 120
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rainfall_core.errors import ConfigError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("simulate", help="simulate a rain facility session (bags + disdrometer log + manifest)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset", metavar="PRESET.toml", help="simulator preset (see sample_configs/sim_*.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="session folder to create (must not exist or be empty)")
    p.add_argument("--segment-duration", metavar="S", type=str, default=None,
                   help="seconds of every constant-rate segment (overrides the preset)")
    p.add_argument("--rates", metavar="R1,R2,...", default=None,
                   help="rain rates in mm/h of the segments of every recording (overrides the preset)")
    p.add_argument("--seed", metavar="N", type=str, default=None, help="random seed (overrides the preset)")
    p.add_argument("--format", choices=("mcap", "sqlite3", "ros1"), default=None,
                   help="bag format (default: the preset's, normally mcap)")
    p.add_argument("--quiet", action="store_true", help="no size estimate or progress bar")
    p.set_defaults(func=run)


def _number(text: str | None, option: str, kind: type) -> float | int | None:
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

    check_output_dir(args.out, inputs=(args.preset,), force_option=None)  # before any work

    seed = _number(args.seed, "--seed", int)
    if seed is not None and seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    duration = _number(args.segment_duration, "--segment-duration", float)
    rates = parse_rates(args.rates) if args.rates is not None else None
    preset = load_preset(args.preset)
    preset = preset.with_overrides(segment_duration_s=duration, rates_mmh=rates, seed=seed, fmt=args.format)
    session = simulate_session(preset, Path(args.out), progress=not args.quiet,
                               note=None if args.quiet else lambda line: print(f"rainfall simulate: {line}",
                                                                               file=sys.stderr, flush=True))
    size = sum(f.stat().st_size for f in session.root.rglob("*") if f.is_file())
    n_seg = len(session.segments)
    print(f"wrote {session.root} ({size / 2**20:.1f} MB): {len(session.recordings)} recording(s), {n_seg} segment(s), "
          f"sensor {session.sensor}, format {preset.fmt}")
    print(f"next: rainfall features {session.root}", file=sys.stderr)
    return 0
