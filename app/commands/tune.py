"""`rainfall tune PROBLEM --out MODEL [--config TOML] [--depths 0,1,2,3] [--degrees 1,2] [--budget S] [--json]`.

Model selection: scores trees (depth, thresholds, basis degree, weight prior) by grouped
cross-validation on the training split of PROBLEM (folds of whole segments, see
``rainfall_core.model.crossval``), prints the leaderboard, trains the best tree on the whole
training split and writes it to MODEL with the leaderboard in its metadata
(``extra["tune"]``). The validation split is never used for choosing; its figures are printed
for the chosen model afterwards.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

#: Leaderboard rows printed in the table (the JSON and the model file hold all of them).
TABLE_ROWS = 15


#: ``rainfall tune --help`` (plain words).
DESCRIPTION = """\
Choose the tree for a dataset: score trees (depth, thresholds, basis degree, weight prior) by
cross-validation on the training split of PROBLEM, with folds of whole segments (neighbouring
windows overlap and share their segment's rain, so random folds would leak), print the
leaderboard, train the best tree on the whole training split and write it to MODEL, with the
leaderboard in the model file. The validation split is never used for choosing; its scores are
printed for the chosen model afterwards.

Examples:
  rainfall features SESSION_DIR --out problem.npz
  rainfall tune problem.npz --out tuned.rfm
  rainfall tune problem.npz --out tuned.rfm --depths 1,2 --degrees 2 --budget 30 --json
  then: rainfall evaluate tuned.rfm problem.npz; rainfall serve SESSION_DIR --model tuned.rfm
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "tune", help="choose depth, thresholds, degree and prior by grouped cross-validation; train the best",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("problem", type=Path, help="regression problem file (.npz or .csv)")
    p.add_argument("--out", type=Path, required=True, help="model file to write (the best tree)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML with a [model] section (base settings) and optionally [tune] (search space)")
    p.add_argument("--depths", default=None, help="comma-separated tree depths to try (default 0,1,2,3)")
    p.add_argument("--degrees", default=None, help="comma-separated basis degrees to try (default 1,2)")
    p.add_argument("--budget", type=float, default=None, metavar="S",
                   help="wall-clock budget in seconds: no new candidate starts after it (default: none)")
    p.add_argument("--metric", default=None, choices=("rmse", "lpd", "rmse25", "elbo"),
                   help="ranking metric of the cross-validated scores (default rmse)")
    p.add_argument("--folds", type=int, default=None, help="number of folds (default 5; fewer groups: fewer folds)")
    p.add_argument("--workers", type=int, default=None, help="processes for the fold fits (default: 2 cores)")
    p.add_argument("--seed", type=int, default=None, help="fold assignment seed (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file (never an input)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def parse_ints(text: str, flag: str) -> tuple[int, ...]:
    from rainfall_core.errors import ConfigError

    out = []
    for part in text.split(","):
        try:
            out.append(int(part))
        except ValueError:
            raise ConfigError(f"{flag}: '{part.strip()}' is not a whole number; give e.g. {flag} 0,1,2") from None
    return tuple(out)


def settings_from_args(args: argparse.Namespace):
    """(ModelConfig, TuneSettings) from --config and the flags (flags win)."""
    from dataclasses import replace

    from rainfall_core.config import Section, load_toml
    from rainfall_core.model import ModelConfig
    from rainfall_core.model.selection import TuneSettings, parse_tune_section
    from rainfall_core.model.settings import parse_model_section

    base, tune = ModelConfig(), TuneSettings()
    if args.config is not None:
        raw = load_toml(args.config)
        base = parse_model_section(Section(raw.get("model", {}), f"{args.config} [model]"))
        if "tune" in raw:
            tune = parse_tune_section(Section(raw["tune"], f"{args.config} [tune]"))
    changes: dict[str, Any] = {}
    if args.depths is not None:
        changes["depths"] = parse_ints(args.depths, "--depths")
    if args.degrees is not None:
        changes["degrees"] = parse_ints(args.degrees, "--degrees")
    for name in ("metric", "folds", "workers", "seed"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.budget is not None:
        changes["budget_s"] = args.budget
    return base, replace(tune, **changes)  # TuneSettings validates itself


def run(args: argparse.Namespace) -> int:
    from app.commands._model_io import tqdm_progress
    from rainfall_core.evaluation import evaluate
    from rainfall_core.fileio import check_output_file
    from rainfall_core.model import save_model
    from rainfall_core.model.selection import build_best, tune
    from rainfall_core.problem import load_problem

    base, settings = settings_from_args(args)  # settings checked before loading data
    from dataclasses import replace

    from rainfall_core.workers import cap_workers, workers_note

    if (note := workers_note(settings.workers, "--workers" if args.workers is not None else "[tune] workers")):
        print(f"rainfall tune: {note}", file=sys.stderr)
        settings = replace(settings, workers=cap_workers(settings.workers or 1))
    check_output_file(args.out, force=args.force, inputs=(args.problem, args.config))
    problem = load_problem(args.problem)
    progress, close = tqdm_progress("tune", enabled=not args.quiet, unit="fit")
    try:
        result = tune(problem, base, settings, progress=progress)
    finally:
        close()
    model = build_best(result, base)
    model.fit(problem.X_train, problem.y_train, feature_names=problem.feature_names)
    save_model(model, args.out, extra={"problem": str(args.problem),
                                       "config": str(args.config) if args.config else None,
                                       "n_val": int(len(problem.y_val)), "tune": result.to_dict()})
    evaluation = evaluate(model, problem)
    if args.json:
        print(json.dumps({"model_file": str(args.out), "problem": str(args.problem), "best": result.best.to_dict(),
                          "tune": result.to_dict(), "evaluation": evaluation}, allow_nan=False))
        return 0
    print(format_leaderboard(result))
    best = result.best
    val = evaluation["val"]["metrics"]
    tail = (f"; validation split: RMSE {val['rmse']:.3f} mm/h, MAE {val['mae']:.3f} mm/h" if val["n"] else
            "; the problem has no validation split")
    truth = evaluation["val"].get("truth")
    if val["n"] and truth is not None:
        tail += f" (against the true rate: RMSE {truth['rmse']:.3f}, MAE {truth['mae']:.3f})"
    print(f"best: {best.candidate.describe()} (CV {result.metric} {_fmt(getattr(best, _metric_key(result.metric)))})"
          f"{tail}; wrote {args.out}")
    from app.commands.evaluate import reference_lines

    for line in reference_lines(evaluation):
        print(line)
    if result.budget_hit:
        print(f"note: the {result.budget_s:g} s budget ran out; {len(result.rows)} candidates were scored",
              file=sys.stderr)
    return 0


def _metric_key(metric: str) -> str:
    from rainfall_core.model.selection import METRICS

    return METRICS[metric][0]


def _fmt(v: float | None, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def format_leaderboard(result, rows: int = TABLE_ROWS) -> str:
    """The leaderboard as a text table (best first)."""
    from rainfall_core.model.selection import prior_name

    head = ["#", "depth", "thresholds (level order)", "deg", "prior", "from", "RMSE", "MAE", "log dens.",
            "RMSE<.25 (kept)", "ELBO/n", "fit s"]
    table = [head]
    for i, r in enumerate(result.rows[:rows], start=1):
        c = r.candidate
        thr = ",".join(f"{h:g}" for h in c.thresholds) or "-"
        if r.error:
            table.append([str(i), str(c.depth), thr, str(c.degree), prior_name(c.prior), c.origin,
                          "failed: " + r.error[:60], "", "", "", "", ""])
            continue
        kept = "-" if r.retention_25 is None else f"{_fmt(r.rmse_25)} ({100 * r.retention_25:.0f} %)"
        table.append([str(i), str(c.depth), thr, str(c.degree), prior_name(c.prior), c.origin, _fmt(r.rmse),
                      _fmt(r.mae), _fmt(r.lpd), kept, _fmt(r.elbo, 2), _fmt(r.fit_s, 2)])
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in table]
    more = len(result.rows) - rows
    header = (f"{len(result.rows)} candidates, {result.folds.describe()}, ranked by CV {result.metric}; "
              f"{result.elapsed_s:.1f} s on {result.workers} worker(s)")
    return "\n".join([header, *lines] + ([f"... {more} more in --json and in the model file"] if more > 0 else []))
