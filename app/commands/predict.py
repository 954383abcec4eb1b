"""`rainfall predict MODEL PROBLEM --out CSV`: one row per sample (train rows, then val rows)
with split, target, prediction, error probability, mixture mean and std, and the expert weights.

`rainfall predict MODEL SESSION --mcap OUT.mcap`: every window of the session's recordings (the
inspector's timeline, built with the dataset settings stored in the model file) as an MCAP file of
the estimate topics (``rainfall_core.io.prediction_mcap``) that opens in Foxglove beside the
original bag, with metadata records a data platform can search (``weather: rain``, rate range,
sensor, model id)."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from rainfall_core.errors import ConfigError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict", help="write per-sample predictions as CSV, or a session's per-window predictions as MCAP",
        description="Run MODEL on every sample of PROBLEM and write CSV columns split, index, [t, source,] "
                    "target_mmh, prediction_mmh, error_prob, mean_mmh, std_mmh, weight_1..weight_M; or on every "
                    "window of SESSION's recordings and write the estimate topics as an MCAP file (--mcap).")
    p.add_argument("model", type=Path, help="model file written by rainfall train or tune")
    p.add_argument("data", type=Path, metavar="PROBLEM|SESSION",
                   help="regression problem file (.npz or .csv) with the model's features, or a session directory")
    p.add_argument("--out", type=Path, default=None, help="CSV file to write for a PROBLEM (atomically)")
    p.add_argument("--mcap", type=Path, default=None, metavar="OUT.mcap",
                   help="MCAP file to write for a SESSION: /rainfall/estimate, /rainfall/error_probability, "
                        "/rainfall/gate_probabilities, /rainfall/expert_weights, /rainfall/disdrometer, "
                        "/rainfall/boxes")
    p.add_argument("--workers", type=int, default=None, help="feature processes for a SESSION (default: as pays off)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file (never an input)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rainfall_core.io.session import is_session_dir

    if is_session_dir(args.data):
        if args.out is not None:
            raise ConfigError(f"{args.data} is a session: predict writes its windows with --mcap OUT.mcap "
                              "(--out CSV is for a problem file)")
        if args.mcap is None:
            raise ConfigError(f"{args.data} is a session: give --mcap OUT.mcap")
        return run_session(args)
    if args.mcap is not None:
        raise ConfigError(f"--mcap needs a SESSION directory (the windows' recordings and times); {args.data} is not "
                          "one (a folder with session.toml)")
    if args.out is None:
        raise ConfigError("give --out CSV for a problem file")
    return run_problem(args)


def run_session(args: argparse.Namespace) -> int:
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.fileio import check_output_file
    from rainfall_core.io.prediction_mcap import file_sha256, model_dataset_overrides, write_prediction_mcap
    from rainfall_core.io.session import MANIFEST_NAME, load_session
    from rainfall_core.model import load_model, read_model_metadata
    from rainfall_core.pipeline import frame_table
    from rainfall_core.timeline import disdrometer_trace, recording_timeline

    session = load_session(args.data)
    inputs = [args.model, session.root / MANIFEST_NAME] + [r.bag for r in session.recordings]
    out = check_output_file(args.mcap, force=args.force, inputs=inputs, option="--mcap")
    model = load_model(args.model)
    extra = read_model_metadata(args.model).get("extra", {})
    cfg = DatasetConfig.from_session(session, **model_dataset_overrides(model, extra))
    if list(getattr(model, "feature_names_", None) or ()) != list(cfg.feature_names):
        raise ConfigError(f"{args.model}: its features ({', '.join(model.feature_names_)}) are not the session's "
                          f"windows' ({', '.join(cfg.feature_names)})")
    timelines = []
    for name in cfg.recordings:
        rec = session.recording(name)
        table = frame_table(session, rec, cfg, progress=True, workers=args.workers)
        timelines.append(recording_timeline(cfg, table, model, disdrometer_trace(session, rec)))
    summary = write_prediction_mcap(out, cfg, model, timelines, model_id=file_sha256(args.model)[:16],
                                    model_file=Path(args.model).name)
    m = summary.metadata
    print(f"wrote {summary.windows} windows of {len(timelines)} recording(s), {sum(summary.counts.values())} messages, "
          f"to {out} (rate {m['rate_min_mmh']}-{m['rate_max_mmh']} mm/h, sensor {m['sensor']}, model {m['model_id']})")
    return 0


def run_problem(args: argparse.Namespace) -> int:
    from rainfall_core.evaluation import check_features
    from rainfall_core.fileio import atomic_open, check_output_file
    from rainfall_core.model import load_model
    from rainfall_core.problem import load_problem

    check_output_file(args.out, force=args.force, inputs=(args.model, args.data))
    model = load_model(args.model)
    problem = load_problem(args.data)
    check_features(model, problem)
    has_t = problem.t_train is not None or problem.t_val is not None
    has_s = problem.source_train is not None or problem.source_val is not None
    header = ["split", "index"] + (["t_s"] if has_t else []) + (["source"] if has_s else []) + \
        ["target_mmh", "prediction_mmh", "error_prob", "mean_mmh", "std_mmh"] + \
        [f"weight_{m + 1}" for m in range(model.n_experts)]
    n_rows = 0
    with atomic_open(args.out, "w") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for split in ("train", "val"):
            X, y = problem.split(split)
            if len(y) == 0:
                continue
            post = model.posterior(X)
            t = getattr(problem, f"t_{split}")
            s = getattr(problem, f"source_{split}")
            for i in range(len(y)):
                row = [split, i]
                if has_t:
                    row.append("" if t is None else repr(float(t[i])))
                if has_s:
                    row.append("" if s is None else str(s[i]))
                row += [repr(float(y[i])), repr(float(post.prediction[i])), repr(float(post.error_prob[i])),
                        repr(float(post.mean[i])), repr(float(post.std[i]))]
                row += [repr(float(w)) for w in post.expert_weights[i]]
                writer.writerow(row)
            n_rows += len(y)
    print(f"wrote {n_rows} rows to {args.out}")
    return 0
