"""`rainfall features CONFIG.toml|SESSION_DIR --out PROBLEM.npz`: bags -> regression problem file.

The dataset is a session directory (its ``session.toml``) or a dataset config TOML in the same
format; the flags override its ``[features]`` table. Frame features are cached per recording,
so a second run with another duration or step only recomputes the windows.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from rainfall_core import settings as S

    def hlp(param: S.Param, text: str) -> str:
        return f"{text} ({param.rule()}; default: the dataset's [features], else {param.default:g})"

    p = subparsers.add_parser(
        "features", help="build the regression problem (window features + rain rate) from bags",
        description="Crop, extract rain noise, compute per-frame features (count, intensity, range, "
                    "normalized MST) and their windowed mean/std; write PROBLEM.npz (or .csv).")
    p.add_argument("dataset", type=Path, help="session directory or dataset config TOML")
    p.add_argument("--out", type=Path, required=True, help="problem file to write (.npz or .csv)")
    p.add_argument("--crop-size", type=float, default=None, metavar="M",
                   help=hlp(S.CROP_SIZE_M, "crop box side in x/y, m"))
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help=hlp(S.DURATION_S, "sampling duration of a window, s"))
    p.add_argument("--step", type=float, default=None, metavar="S",
                   help=hlp(S.STEP_S, "distance between window starts, s"))
    p.add_argument("--noise", choices=S.NOISE.choices, default=None,
                   help=f"rain-noise extraction mode (default: the dataset's [features], else {S.NOISE.default})")
    p.add_argument("--recordings", default=None, help="comma-separated recording names (default: all)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on a Dask distributed cluster (workers must see the bags at the same paths)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes")
    p.add_argument("--no-cache", action="store_true", help="recompute frame features, ignore the cache")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--allow-partial", action="store_true",
                   help="read on past cloud messages a damaged bag cannot deliver (default: stop with an error "
                        "naming bag, topic and position); the loss is printed and stored in the problem "
                        "file's metadata (.npz only)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.errors import ConfigError
    from rainfall_core.fileio import check_output_file
    from rainfall_core.pipeline import build_problem
    from rainfall_core.problem import save_problem

    out: Path = args.out
    if out.suffix.lower() not in (".npz", ".csv"):
        raise ConfigError(f"--out {out}: the problem file must end in .npz or .csv")
    check_output_file(out, force=args.force, inputs=(args.dataset,))
    if args.allow_partial and out.suffix.lower() != ".npz":
        raise ConfigError(f"--out {out}: --allow-partial needs an .npz problem file (a CSV has no place to "
                          "record what was lost)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    from rainfall_core.workers import cap_workers, workers_note

    if (note := workers_note(args.workers)) is not None and args.scheduler is None:
        print(f"rainfall features: {note}", file=sys.stderr)
        args.workers = cap_workers(args.workers)
    recordings = [r.strip() for r in args.recordings.split(",") if r.strip()] if args.recordings else None
    cfg = DatasetConfig.load(args.dataset, crop_size_m=args.crop_size, duration_s=args.duration, step_s=args.step,
                             noise=args.noise, recordings=recordings,
                             cache=False if args.no_cache else None)
    if args.allow_partial:
        cfg = dataclasses.replace(cfg, allow_partial=True)
    # Again with every file the session names: the problem file may not replace a bag or a log.
    session = cfg.session
    check_output_file(out, force=args.force, inputs=(args.dataset, session.manifest_path, session.map_file,
                                                     session.disdrometer.csv, *(r.bag for r in session.recordings)))
    from rainfall_core.session_checks import check_session

    for warning in check_session(cfg).build_warnings:  # before the long build: an empty split is known now
        print(f"rainfall: warning: {warning}", file=sys.stderr)
    problem = build_problem(cfg, progress=not args.quiet, scheduler=args.scheduler, workers=args.workers)
    save_problem(problem, out)
    print(f"wrote {out}: {len(problem.y_train)} training and {len(problem.y_val)} validation windows, "
          f"{problem.n_features} features ({', '.join(problem.feature_names)}); crop {cfg.box.size_m:g} m, "
          f"{cfg.duration_s:g} s windows every {cfg.step_s:g} s, noise '{cfg.noise.mode}'", file=sys.stderr)
    for warning in problem.metadata.get("warnings", []):  # e.g. all-zero features, naming the gate
        print(f"rainfall: warning: {warning}", file=sys.stderr)
    partial = problem.metadata.get("partial")
    if partial:
        for name, rec in partial["recordings"].items():
            print(f"rainfall: warning: recording '{name}' ({rec['bag']} topic {rec['topic']}): "
                  f"{rec['lost_messages']} of {rec['lost_messages'] + rec['read_messages']} messages "
                  f"({100 * rec['lost_fraction']:.1f} %) could not be read and were skipped "
                  "(--allow-partial; recorded in the file's metadata)", file=sys.stderr)
            if rec.get("background_lost_messages"):
                print(f"rainfall: warning: recording '{name}': the background occupancy pass could not read "
                      f"{rec['background_lost_messages']} messages; static voxels come from the others",
                      file=sys.stderr)
            for note in rec["notes"][:5]:
                print(f"  {note}", file=sys.stderr)
            if len(rec["notes"]) > 5:
                print(f"  ... {len(rec['notes']) - 5} more places (see the metadata)", file=sys.stderr)
    return 0
