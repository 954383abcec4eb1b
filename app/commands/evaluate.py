"""`rainfall evaluate MODEL PROBLEM [--json]`: RMSE, MAE, mean log predictive density, and RMSE
with retention below each error-probability cutoff (0.25, 0.10), for the train and validation
splits. ``--json`` prints :func:`rainfall_core.evaluation.evaluate`: per split the one schema of
``score_split`` (the experiments' results.json per split)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="RMSE, MAE, log density and uncertainty-filtered RMSE/retention of a model on a problem file",
        description="Evaluate MODEL on both splits of PROBLEM: RMSE and MAE of all samples, the mean log "
                    "predictive density of the targets (log dens., higher is better), and the RMSE of the "
                    "samples whose error probability is below each cutoff, with the fraction kept.")
    p.add_argument("model", type=Path, help="model file written by rainfall train or tune")
    p.add_argument("problem", type=Path, help="regression problem file (.npz or .csv) with the model's features")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object instead of a table: per split metrics, retention curve and "
                        "calibration, the schema of the experiments' results.json")
    from rainfall_core.settings import CUTOFF, DEFAULT_CUTOFFS

    default = ",".join(f"{c:g}" for c in DEFAULT_CUTOFFS)
    p.add_argument("--cutoffs", default=default,
                   help=f"comma-separated error-probability cutoffs, each {CUTOFF.rule()} (default {default})")
    p.set_defaults(func=run)


def parse_cutoffs(text: str) -> tuple[float, ...]:
    from rainfall_core.errors import ConfigError
    from rainfall_core.settings import check_cutoffs

    out = []
    for part in text.split(","):
        try:
            c = float(part)
        except ValueError:
            raise ConfigError(f"--cutoffs: '{part.strip()}' is not a number") from None
        out.append(c)
    return check_cutoffs(out, "--cutoffs")


def run(args: argparse.Namespace) -> int:
    from rainfall_core.evaluation import evaluate
    from rainfall_core.model import load_model
    from rainfall_core.problem import load_problem

    cutoffs = parse_cutoffs(args.cutoffs)
    model = load_model(args.model)
    problem = load_problem(args.problem)
    result = evaluate(model, problem, cutoffs=cutoffs)
    if args.json:
        print(json.dumps({"model_file": str(args.model), "problem": str(args.problem), **result}, allow_nan=False))
        return 0
    print(format_table(result, cutoffs))
    return 0


def format_table(result: dict[str, Any], cutoffs: tuple[float, ...]) -> str:
    """The evaluation as a small text table (one row per split), from each split's ``metrics``."""
    from rainfall_core.evaluation import cutoff_key

    head = (["split", "n", "RMSE mm/h", "MAE mm/h", "log dens.", "mean err.p"]
            + [f"< {c:g}: RMSE (kept)" for c in cutoffs])
    rows = [head]
    for split in ("train", "val"):
        r = result[split]["metrics"]
        if r["n"] == 0:
            rows.append([split, "0", "(empty split)", "", "", ""] + [""] * len(cutoffs))
            continue
        cells = [split, str(r["n"])] + [_cell(r[k]) for k in ("rmse", "mae", "lpd", "mean_error_prob")]
        for c in cutoffs:
            f = r["cutoffs"][cutoff_key(c)]
            cells.append(f"{_cell(f['rmse'])} ({100 * f['retention']:.1f} %)")
        rows.append(cells)
    for split in ("train", "val"):
        t = result[split].get("truth")
        if t is None:
            continue
        if t["n"] == 0:
            rows.append([f"{split} vs truth", "0", "(empty split)", "", "", ""] + [""] * len(cutoffs))
            continue
        cells = [f"{split} vs truth", str(t["n"])] + [_cell(t[k]) for k in ("rmse", "mae")] + ["", ""]
        for c in cutoffs:
            f = t["cutoffs"][cutoff_key(c)]
            cells.append(f"{_cell(f['rmse'])} ({100 * f['retention']:.1f} %)")
        rows.append(cells)
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    m = result["model"]
    lines.insert(0, f"depth {m['depth']}, thresholds {', '.join(f'{h:g}' for h in m['thresholds']) or 'none'} mm/h")
    lines += reference_lines(result)
    return "\n".join(lines)


def reference_lines(result: dict[str, Any]) -> list[str]:
    """One line per split with a ``reference`` block: the target's own error and the model's excess."""
    out = []
    for split in ("train", "val"):
        ref = result[split].get("reference")
        if not ref or ref.get("floor_rmse") is None:
            continue
        what = "RMS(target - truth)" if ref["source"] == "truth" else "RMS of the disdrometer's counting noise"
        out.append(f"{split}: reference floor {ref['floor_rmse']:.3f} mm/h ({what}); the model's excess "
                   f"sqrt(RMSE^2 - floor^2) = {_cell(ref['excess_rmse'])} mm/h")
    return out


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"
