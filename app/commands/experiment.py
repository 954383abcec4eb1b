"""`rainfall experiment CONFIG --out DIR`: run the paper's parameter studies (Table I, Figs. 1, 5-7).

The config is validated completely (session or preset, every sweep value) before any long work
starts; then the session is simulated once into a cache (or the user's session is read), features
are built and shared between runs, one model per configuration is trained and evaluated, and
results.json, table.md and figures/*.html are written into DIR.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experiment", help="reproduce the paper's studies: tree depth, sampling duration, crop box, uncertainty filter",
        description="Run an experiment config (e.g. sample_configs/experiments_primary.toml): "
                    "Table I as table.md, every number in results.json, figures as self-contained HTML.")
    p.add_argument("config", type=Path, help="experiment TOML")
    p.add_argument("--out", type=Path, required=True, help="output folder (must not exist or be empty)")
    p.add_argument("--force", action="store_true", help="replace the output folder of an earlier run")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where simulated sessions are kept (overrides [session].cache_dir)")
    p.add_argument("--png", action="store_true",
                   help="also write PNG copies of the figures (headless chromium; skipped if absent)")
    p.add_argument("--check", action="store_true", help="validate the config and exit")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rainfall_core.errors import OutputExistsError
    from rainfall_core.experiments import load_experiment_config, run_experiment
    from rainfall_core.experiments.runner import plan
    from rainfall_core.fileio import check_output_dir

    out: Path = args.out
    # Refuse an occupied output folder before the (long) work, not after it.
    check_output_dir(out, force=args.force, inputs=(args.config,))
    if args.force and out.is_dir() and any(out.iterdir()) and not (out / "results.json").is_file():
        # --force replaces an earlier run's folder, not any folder (a typo of --out must not
        # remove a home or a project folder).
        raise OutputExistsError(f"--out {out}: holds no results.json, so it is not an earlier experiment's "
                                "output; not replacing it even with --force (choose a new folder)")
    from rainfall_core.experiments.sensor_study import is_sensor_study
    if is_sensor_study(args.config):
        return _run_sensor_study(args)
    cfg = load_experiment_config(args.config, cache_dir=args.cache_dir)
    # Again with the session's files: --force may not remove the data or the session cache.
    spec = cfg.session
    check_output_dir(out, force=args.force, inputs=(args.config, spec.dir, spec.preset,
                                                   spec.cache_dir if spec.simulated else None))
    feature_sets, trained_by = plan(cfg)
    n_runs = len(cfg.runs)
    n_models = len(set(trained_by.values()))
    if not args.quiet or args.check:
        print(f"{cfg.path}: {len(cfg.sweeps)} sweep(s), {n_runs} configurations, {n_models} models to train, "
              f"{len(feature_sets)} feature set(s)", file=sys.stderr)
    if args.check:
        return 0
    # A terminated run (kill, CI timeout) unwinds like Ctrl-C (app.cli), so partial outputs are removed.
    results = run_experiment(cfg, out, progress=not args.quiet, force=args.force, png=args.png)
    print(f"wrote {out / 'results.json'}, {out / 'table.md'} and {len(results['figures']['files'])} figures "
          f"in {out / 'figures'} ({results['timing']['total_s'] / 60:.1f} min)")
    return 0



def _run_sensor_study(args: argparse.Namespace) -> int:
    """A config with ``kind = "sensors"``: train on one sensor, evaluate on the others
    (``rainfall_core.experiments.sensor_study``)."""
    from rainfall_core.experiments.sensor_study import load_sensor_study, run_sensor_study
    from rainfall_core.fileio import check_output_dir

    cfg = load_sensor_study(args.config, cache_dir=args.cache_dir)
    specs = [s.spec for s in cfg.sessions]
    check_output_dir(args.out, force=args.force, inputs=(args.config, *[s.dir for s in specs],
                                                         *[s.preset for s in specs],
                                                         *[s.cache_dir for s in specs if s.simulated]))
    n = len(cfg.runs) * len(cfg.feature_sets)
    print(f"{cfg.path}: sensor study, {len(cfg.sessions)} session(s), {n} models to train", file=sys.stderr)
    if args.check:
        return 0
    results = run_sensor_study(cfg, args.out, progress=not args.quiet, force=args.force)
    print(f"wrote {args.out / 'results.json'} and {args.out / 'table.md'} ({results['elapsed_s'] / 60:.1f} min)")
    return 0
