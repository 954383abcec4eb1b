"""Which value should a broad mixture predict? The figures of the README's "Prediction at
set-point changes" (model section), measured on a simulated session against the disdrometer's
targets and against the truth the simulator knows.

Usage::

    python3 docs/prediction_rule.py                                    # the demo session, its default model
    python3 docs/prediction_rule.py --depth 0 --degree 1 --prior firm  # the demo, tune's pick there
    python3 docs/prediction_rule.py --preset sample_configs/sim_primary.toml --seed 1
    python3 docs/prediction_rule.py --preset sample_configs/sim_secondary.toml --seed 1 \\
        --config sample_configs/secondary.toml

The session is simulated once into the project's session cache (as ``rainfall demo`` and
``rainfall experiment`` do); the model is the default tree of ``--config`` (default: the primary
settings), trained on the session's training windows at the default dataset settings.

Every window of every recording is scored, the windows of the problem file (training,
validation) and the ones outside it: windows in a segment's trimmed ground truth and windows that
span a set-point change (where the issue saw the prediction at 0 mm/h). The truth of a window is
the mean rain rate in the lidar's volume over its frames, from the session's truth table
(``truth.csv``, ``FrameTable.truth_mmh``): the same truth as the problem file's ``truth_*``
columns and ``rainfall evaluate``'s scores against the truth.

Rules compared, each from the same posterior (expert weights, means, stds on the support):

- ``project``: this project's rule (``rainfall_core.model.mixture.summarize``): the local
  maximum with the largest windowed mass, a maximum at a support edge included, ties within
  0.01 to the higher density;
- ``paper``: the paper's and its published code's rule: only interior local maxima, the largest
  windowed mass (a mixture without one, e.g. decreasing from 0 mm/h, falls back to ``project``);
- ``median``: the mixture's median (exact CDF); ``mean``: its mean.

Each rule's error probability is 1 - the mixture's mass in the +-max(5 %, 5 mm/h) window around
its own prediction, so "below 25 %" compares what each rule would stand behind.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RULES = ("project", "paper", "median", "mean")
SETS = ("train", "val", "trimmed", "transition")


def rule_predictions(post, *, window_rel: float, window_floor: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{rule: (prediction (N,), error probability (N,))} of a ``MixturePosterior``."""
    from rainfall_core.model import mixture
    from rainfall_core.model.pdf_grid import mixture_quantiles

    w, mu, sd, support = post.expert_weights, post.expert_means, post.expert_stds, post.support
    log_z = mixture.support_log_mass(mu, sd, support)

    def err_at(pred: np.ndarray) -> np.ndarray:
        lo, hi = mixture.window_bounds(pred, rel=window_rel, floor=window_floor, support=support)
        return np.clip(1.0 - mixture.window_mass(lo, hi, w, mu, sd, log_z), 0.0, 1.0)

    out = {"project": (np.asarray(post.prediction), np.asarray(post.error_prob))}
    # The paper's rule: interior maxima only, the largest mass (argmax, no tie rule).
    cand, valid, mass = post.candidates, post.candidate_valid, post.candidate_mass
    interior = valid & (cand > support[0] + 1e-9) & (cand < support[1] - 1e-9)
    pick = np.argmax(np.where(interior, mass, -1.0), axis=1)
    rows = np.arange(len(cand))
    has = interior.any(axis=1)
    paper = np.where(has, cand[rows, pick], post.prediction)
    out["paper"] = (paper, err_at(paper))
    (median,) = mixture_quantiles(w, mu, sd, support, (0.5,))
    out["median"] = (median, err_at(median))
    mean = np.asarray(post.mean)
    out["mean"] = (mean, err_at(mean))
    return out


def window_truth(table, start: np.ndarray, frames_per_window: int) -> np.ndarray:
    """(N,) mean true rate in the lidar's volume over each window's frames (the session's truth table)."""
    from rainfall_core.features.windows import mean_over_windows

    if table.truth_mmh is None:
        raise SystemExit("the session has no truth table ([truth] in session.toml): nothing to score against")
    return np.asarray(mean_over_windows(table.truth_mmh, start, frames_per_window), float)


def calibration_error(truth: np.ndarray, pred: np.ndarray, err: np.ndarray, *, window_rel: float,
                      window_floor: float, support: tuple[float, float]) -> float:
    """Bin-weighted |share of truths outside the prediction's window - mean error probability|
    (ten bins, ``rainfall_core.evaluation.calibration_table``): is the error probability right?"""
    from rainfall_core.evaluation import calibration_table

    rows = calibration_table(truth, pred, err, window_rel=window_rel, window_floor_mmh=window_floor, support=support)
    n = sum(r.count for r in rows)
    return float(sum(r.count * abs(r.observed_outside - r.mean_error_prob) for r in rows if r.count) / n)


def score(rows: dict[str, list[np.ndarray]], cutoff: float, *, window_rel: float, window_floor: float,
          support: tuple[float, float]) -> dict[str, dict[str, dict[str, float]]]:
    """Per set and rule: n, RMSE vs target and vs truth, MAE vs truth, share at an edge, RMSE vs
    truth below the cutoff and the share kept, the error probability's calibration vs the truth."""
    kind = np.concatenate(rows["set"])
    truth = np.concatenate(rows["truth"])
    target = np.concatenate(rows["target"])
    support_hi = float(rows["support_hi"][0][0])
    out: dict[str, dict[str, dict[str, float]]] = {}
    for s in SETS:
        sel = kind == s
        if not sel.any():
            continue
        out[s] = {}
        for r in RULES:
            pred = np.concatenate(rows[f"{r}_pred"])[sel]
            err = np.concatenate(rows[f"{r}_err"])[sel]
            d_truth = pred - truth[sel]
            keep = err < cutoff
            edge = (pred < 0.5) | (pred > support_hi - 0.5)
            tgt = target[sel]
            out[s][r] = {"n": int(sel.sum()),
                         "rmse_target": float(np.sqrt(np.nanmean((pred - tgt) ** 2))) if np.isfinite(tgt).any()
                         else float("nan"),
                         "rmse_truth": float(np.sqrt(np.mean(d_truth ** 2))),
                         "mae_truth": float(np.mean(np.abs(d_truth))),
                         "at_edge": float(edge.mean()), "kept": float(keep.mean()),
                         "calibration_truth": calibration_error(truth[sel], pred, err, window_rel=window_rel,
                                                                window_floor=window_floor, support=support),
                         "rmse_truth_kept": float(np.sqrt(np.mean(d_truth[keep] ** 2))) if keep.any() else float("nan")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", type=Path, default=ROOT / "sample_configs" / "sim_demo.toml")
    ap.add_argument("--seed", type=int, default=None, help="simulation seed (default: the preset's)")
    ap.add_argument("--config", type=Path, default=None, help="model config TOML (default: the primary settings)")
    ap.add_argument("--depth", type=int, default=None, help="tree depth (default: the config's)")
    ap.add_argument("--thresholds", default=None, help="level-order thresholds, mm/h (e.g. 18.6)")
    ap.add_argument("--degree", type=int, default=None, help="basis degree (default: the config's)")
    ap.add_argument("--prior", choices=("paper", "firm"), default=None,
                    help="weight prior (rainfall_core.model.selection.PRIOR_PRESETS; default: the config's)")
    ap.add_argument("--cutoff", type=float, default=0.25)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig, load_model_config
    from rainfall_core.pipeline import build_problem, frame_table, table_windows
    from rainfall_core.simulation import load_preset
    from rainfall_core.simulation.cache import simulated_session

    load_preset(args.preset)  # a bad preset fails here, before any simulation
    folder, _ = simulated_session(args.preset, args.seed, progress=True)
    session = load_session(folder)
    cfg = DatasetConfig.from_session(session)
    config = load_model_config(args.config) if args.config else ModelConfig()
    if args.degree is not None:
        config = replace(config, degree=args.degree)
    if args.thresholds is not None:
        values = [float(v) for v in args.thresholds.split(",")]
        config = config.with_tree(len(values).bit_length(), values)
    elif args.depth is not None:
        config = replace(config, depth=args.depth)
    if args.prior is not None:
        from rainfall_core.model.selection import PRIOR_PRESETS

        config = replace(config, prior=PRIOR_PRESETS[args.prior])
    problem = build_problem(cfg, progress=True)
    model = config.build().fit(problem.X_train, problem.y_train, feature_names=list(problem.feature_names))
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("set", "truth", "target", "support_hi")}
    for r in RULES:
        rows[f"{r}_pred"], rows[f"{r}_err"] = [], []
    for rec in cfg.recordings:
        table = frame_table(session, rec, cfg, progress=True)
        w = table_windows(table, cfg, kept_only=False)
        if not len(w.start):
            continue
        from rainfall_core.timeline import window_kinds

        t = np.asarray(table.t_s, float)
        J = cfg.frames_per_window
        kind = window_kinds(t[w.start], t[w.start + J - 1], w.group, session.segments_of(rec))
        split = np.where(w.group % 2 == 1, "val", "train")
        rows["set"].append(np.where(kind == "kept", split, kind))
        rows["truth"].append(window_truth(table, np.asarray(w.start), J))
        rows["target"].append(np.asarray(w.y, float))
        rows["support_hi"].append(np.array([model.support[1]]))
        post = model.posterior(np.asarray(w.X, float))
        for r, (pred, err) in rule_predictions(post, window_rel=model.window_rel,
                                               window_floor=model.window_floor_mmh).items():
            rows[f"{r}_pred"].append(pred)
            rows[f"{r}_err"].append(err)
    result = score(rows, args.cutoff, window_rel=model.window_rel, window_floor=model.window_floor_mmh,
                   support=model.support)
    print(f"session {folder.name}: model depth {model.depth}, thresholds {list(model.thresholds)}, "
          f"support {list(model.support)}; cutoff {args.cutoff:g}")
    print("| windows | rule | n | RMSE vs target | RMSE vs truth | MAE vs truth | at an edge | kept < cutoff "
          "| RMSE vs truth of the kept | calibration vs truth |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for s, by_rule in result.items():
        for r, m in by_rule.items():
            print(f"| {s} | {r} | {m['n']} | {m['rmse_target']:.2f} | {m['rmse_truth']:.2f} | {m['mae_truth']:.2f} | "
                  f"{100 * m['at_edge']:.0f} % | {100 * m['kept']:.1f} % | {m['rmse_truth_kept']:.2f} | "
                  f"{m['calibration_truth']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
