"""`rainfall train PROBLEM [--config TOML] [--depth D] [--thresholds a,b,...] --out MODEL`.

Trains the mixture-of-experts tree on the training split of a regression problem file (.npz or
.csv) and writes one self-describing model file. Settings come from the ``[model]`` section of
the config (default: the paper's primary set), overridden by --depth / --thresholds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train the mixture-of-experts model on a regression problem file",
        description="Train the gates and experts on the training split of PROBLEM (.npz or .csv) and write "
                    "MODEL (a versioned .npz, no pickle). Thresholds are mm/h in level order "
                    "(depth 2: 20,10,40).")
    p.add_argument("problem", type=Path, help="regression problem file (.npz or .csv)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML with a [model] section (e.g. sample_configs/primary.toml)")
    from rainfall_core.settings import DEPTH

    p.add_argument("--depth", type=int, default=None,
                   help=f"tree depth (0 = one expert; {DEPTH.rule()}); default from the config, else {DEPTH.default}")
    p.add_argument("--thresholds", default=None,
                   help="comma-separated gate thresholds in level order, mm/h (fixes the depth: 2^D - 1 values)")
    p.add_argument("--out", type=Path, required=True, help="model file to write (e.g. model.rfm)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file (never an input)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.commands._model_io import parse_thresholds, tqdm_progress
    from rainfall_core import settings as S
    from rainfall_core.fileio import check_output_file
    from rainfall_core.model import ModelConfig, load_model_config, save_model
    from rainfall_core.problem import load_problem

    cfg = load_model_config(args.config) if args.config is not None else ModelConfig()
    thresholds = parse_thresholds(args.thresholds) if args.thresholds is not None else None
    if args.depth is not None:
        S.DEPTH.check(args.depth, "--depth")
    model = cfg.build(depth=args.depth, thresholds=thresholds)  # settings checked before loading data
    check_output_file(args.out, force=args.force, inputs=(args.problem, args.config))
    problem = load_problem(args.problem)
    progress, close = tqdm_progress("train", enabled=not args.quiet)
    t0 = time.perf_counter()
    try:
        model.fit(problem.X_train, problem.y_train, feature_names=problem.feature_names, progress=progress)
    finally:
        close()
    fit_s = time.perf_counter() - t0
    save_model(model, args.out, extra={"problem": str(args.problem),
                                       "config": str(args.config) if args.config else None,
                                       "n_val": int(len(problem.y_val))})
    m = model.training_metrics_
    dead = [f"gate {g.index + 1}" for g in model.gates_ if not g.trained] + \
           [f"expert {e.index + 1}" for e in model.experts_ if not e.trained]
    print(f"trained depth {model.depth} (thresholds {', '.join(f'{h:g}' for h in model.thresholds) or 'none'}) "
          f"on {m['n_train']} samples x {model.n_features_in_} features in {fit_s:.2f} s; "
          f"train RMSE {m['train_rmse']:.3f} mm/h; wrote {args.out}")
    if model.support_warning:
        print(f"warning: {model.support_warning}", file=sys.stderr)
    if dead:
        print(f"note: untrained (no samples / one class in range): {', '.join(dead)}", file=sys.stderr)
    return 0
