"""Sensor independence, shown: train on one sensor's sessions, evaluate on another's.

The paper claims that the method is sensor independent from two Velodyne sensors. A study config
with ``kind = "sensors"`` names sessions of different sensors (simulated presets or recordings)
and runs, each training the configured model on the training split of one session (or of several
pooled) and evaluating it on the validation split of its own sensor and on every window of the
others (none of which it saw)::

    name = "sensors"
    kind = "sensors"

    [[sessions]]                  # one per sensor: a simulator preset + seed, or dir = "..."
    name = "VLS-128"
    preset = "sim_sensors_vls128.toml"
    seed = 1

    [model]                       # as in every experiment config
    depth = 2

    [features]                    # the dataset of every session: duration_s, crop_size_m, step_s
    noise = "none"                # (unset: the defaults of rainfall_core.settings)

    [feature_sets]                # per-frame features: every run is done with each set
    all = ["count", "intensity", "range", "mst"]
    geometry = ["count", "range", "mst"]

    [[runs]]
    train = ["VLS-128"]           # one session, or several pooled
    evaluate = ["VLS-128", "OS1-64"]

Outputs (written into a temporary folder and renamed, like ``rainfall experiment``'s):
``results.json`` (every score: per run, feature set and evaluated session, the validation split,
the training split and all windows, in the one scoring schema of
:func:`rainfall_core.evaluation.score_split`, plus the bias and the sessions' point counts) and
``table.md`` (the table the README shows).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from rainfall_core.config import Section, load_toml
from rainfall_core.errors import ConfigError
from rainfall_core.model.settings import ModelConfig, parse_model_section

KIND = "sensors"


@dataclass(frozen=True)
class StudySession:
    name: str
    spec: Any  # experiments.config.SessionSpec


@dataclass(frozen=True)
class StudyRun:
    train: tuple[str, ...]
    evaluate: tuple[str, ...]

    @property
    def label(self) -> str:
        return " + ".join(self.train)


@dataclass(frozen=True)
class SensorStudyConfig:
    path: Path
    name: str
    title: str
    sessions: tuple[StudySession, ...]
    model: ModelConfig
    features: dict[str, Any]
    feature_sets: dict[str, tuple[str, ...]]
    runs: tuple[StudyRun, ...]
    cutoffs: tuple[float, ...] = (0.25, 0.10)
    extra: dict[str, Any] = field(default_factory=dict)

    def session(self, name: str) -> StudySession:
        return next(s for s in self.sessions if s.name == name)


def is_sensor_study(path: str | os.PathLike[str]) -> bool:
    """Whether the experiment config at ``path`` is a sensor study (``kind = "sensors"``)."""
    try:
        return load_toml(path).get("kind") == KIND
    except Exception:  # noqa: BLE001 - the experiment loader reports a bad file
        return False


def load_sensor_study(path: str | os.PathLike[str], *, cache_dir: str | os.PathLike[str] | None = None
                      ) -> SensorStudyConfig:
    """Parse and check a sensor study config (ConfigError naming the file and key)."""
    from rainfall_core import settings as S
    from rainfall_core.experiments.config import _session_spec
    from rainfall_core.features import check_feature_names

    p = Path(path)
    root = Section(load_toml(p), str(p))
    name = root.str("name", p.stem)
    title = root.str("title", name)
    if root.str("kind", KIND) != KIND:
        raise ConfigError(f"{p}: kind must be '{KIND}'")
    if not root.has("sessions"):
        raise ConfigError(f"{p}: give the [[sessions]] of the sensors")
    sessions: list[StudySession] = []
    for sec in root.subs("sessions", required=True):
        sname = sec.str("name")
        if any(s.name == sname for s in sessions):
            raise ConfigError(f"{sec.where}: session name '{sname}' appears twice")
        spec_table = {key: sec.table[key] for key in sec.table if key != "name"}
        sessions.append(StudySession(sname, _session_spec(Section(spec_table, sec.where), p, cache_dir)))
    model = parse_model_section(root.sub("model"))
    fsec = root.sub("features")
    features = {"duration_s": S.DURATION_S.read(fsec), "crop_size_m": S.CROP_SIZE_M.read(fsec),
                "step_s": S.STEP_S.read(fsec), "noise": fsec.str("noise", None, choices=S.NOISE_MODES),
                "platforms": tuple(fsec.strs("platforms", list(S.PLATFORMS)))}
    fsec.reject_unknown()
    sets_sec = root.sub("feature_sets")
    feature_sets: dict[str, tuple[str, ...]] = {}
    for key in list(sets_sec.table):
        names = tuple(sets_sec.strs(key))
        check_feature_names(names, where=f"{sets_sec.where} {key}")
        feature_sets[key] = names
    if not feature_sets:
        feature_sets = {"all": tuple(S.FRAME_FEATURES)}
    known = {s.name for s in sessions}
    runs = []
    for sec in root.subs("runs", required=True):
        train = list(sec.strs("train")) if isinstance(sec.table.get("train"), list) else [sec.str("train")]
        evaluate = list(sec.strs("evaluate", train))
        sec.reject_unknown()
        for n in (*train, *evaluate):
            if n not in known:
                raise ConfigError(f"{sec.where}: session '{n}' is not one of the [[sessions]] "
                                  f"({', '.join(sorted(known))})")
        runs.append(StudyRun(tuple(train), tuple(evaluate)))
    if not runs:
        raise ConfigError(f"{p}: give at least one [[runs]] (train = ..., evaluate = [...])")
    esec = root.sub("evaluation")
    cutoffs = tuple(esec.floats("cutoffs", [0.25, 0.10], positive=True))
    esec.reject_unknown()
    root.str("kind", KIND)
    root.reject_unknown()
    return SensorStudyConfig(p, name, title, tuple(sessions), model, features, feature_sets, tuple(runs),
                             cutoffs=cutoffs)


# ----------------------------------------------------------------------------------------- run


def _problem(session, cfg: SensorStudyConfig, frame_features: tuple[str, ...], progress: bool):
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.pipeline import build_problem

    f = cfg.features
    overrides = {"crop_size_m": f["crop_size_m"], "duration_s": f["duration_s"], "step_s": f["step_s"],
                 "frame_features": list(frame_features)}
    if f["noise"] is not None:
        overrides["noise"] = f["noise"]
    recs = [r.name for r in session.recordings if r.platform in f["platforms"]]
    dcfg = DatasetConfig.from_session(session, recordings=recs, **overrides)
    return build_problem(dcfg, progress=progress)


def _scores(model, X, y, cutoffs, truth=None) -> dict[str, Any]:
    """The one scoring schema (``evaluation.score_model``: ``metrics`` against the target and,
    where the simulator knows it, ``truth`` against the true rate and ``reference`` with the
    target's own error), with the bias (mean prediction - target) added."""
    from rainfall_core.evaluation import score_model

    split, pred, _err = score_model(model, X, y, cutoffs=cutoffs, truth=truth)
    split["metrics"]["bias"] = float(np.mean(pred - y)) if len(y) else None
    if truth is not None and "truth" in split:
        split["truth"]["bias"] = float(np.mean(pred - truth)) if len(y) else None
    return split


def _joined(a, b):
    return None if a is None or b is None else np.concatenate([a, b])


def run_sensor_study(cfg: SensorStudyConfig, out_dir: str | os.PathLike[str], *, progress: bool = True,
                     force: bool = False) -> dict[str, Any]:
    """Run every run of ``cfg`` with every feature set; write results.json and table.md."""
    from rainfall_core.experiments.runner import ensure_session
    from rainfall_core.fileio import atomic_directory

    t0 = time.perf_counter()

    def say(text: str) -> None:
        if progress:
            print(f"[sensor study] {text} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

    sessions: dict[str, Any] = {}
    info: dict[str, Any] = {}
    for s in cfg.sessions:
        say(f"session {s.name}")
        session, desc = ensure_session(cast(Any, _SessionHolder(s.spec)), progress=progress)
        sessions[s.name] = session
        info[s.name] = {**desc, "sensor": session.sensor}
    problems: dict[tuple[str, str], Any] = {}
    for fs_name, names in cfg.feature_sets.items():
        for s in cfg.sessions:
            say(f"features {fs_name} of {s.name}")
            problems[(fs_name, s.name)] = _problem(sessions[s.name], cfg, names, progress)
    results: dict[str, Any] = {"format": "lidar-rainfall-sensor-study", "version": 1, "name": cfg.name,
                               "title": cfg.title, "sessions": info, "features": _jsonable(cfg.features),
                               "feature_sets": {k: list(v) for k, v in cfg.feature_sets.items()}, "runs": []}
    for s in cfg.sessions:
        for fs_name in cfg.feature_sets:
            p = problems[(fs_name, s.name)]
            counts = p.X_train[:, list(p.feature_names).index("mean_count")] if "mean_count" in p.feature_names \
                else np.zeros(0)
            info[s.name].setdefault("windows", {})[fs_name] = {"train": int(len(p.y_train)), "val": int(len(p.y_val))}
            if len(counts):
                info[s.name]["mean_points_per_frame"] = float(np.mean(counts))
    for run in cfg.runs:
        for fs_name in cfg.feature_sets:
            say(f"train on {run.label} ({fs_name})")
            X = np.concatenate([problems[(fs_name, n)].X_train for n in run.train])
            y = np.concatenate([problems[(fs_name, n)].y_train for n in run.train])
            columns = list(problems[(fs_name, run.train[0])].feature_names)
            model = cfg.model.build().fit(X, y, feature_names=columns)
            row: dict[str, Any] = {"train": list(run.train), "feature_set": fs_name, "n_train": int(len(y)),
                                   "evaluations": {}}
            for ev in run.evaluate:
                p = problems[(fs_name, ev)]
                own = ev in run.train
                entry = {"seen_in_training": own,
                         "val": _scores(model, p.X_val, p.y_val, cfg.cutoffs, p.truth_val),
                         "train": _scores(model, p.X_train, p.y_train, cfg.cutoffs, p.truth_train)}
                if not own:  # none of its windows were seen: every window is held out
                    entry["all"] = _scores(model, np.concatenate([p.X_train, p.X_val]),
                                           np.concatenate([p.y_train, p.y_val]), cfg.cutoffs,
                                           _joined(p.truth_train, p.truth_val))
                row["evaluations"][ev] = entry
            results["runs"].append(row)
    results["elapsed_s"] = time.perf_counter() - t0
    out = Path(out_dir)
    with atomic_directory(out, replace=force) as tmp:
        (tmp / "results.json").write_text(json.dumps(results, indent=1, default=float) + "\n", encoding="utf-8")
        (tmp / "table.md").write_text(render_table(results), encoding="utf-8")
    say(f"wrote {out / 'results.json'} and {out / 'table.md'}")
    return results


class _SessionHolder:
    """What ``runner.ensure_session`` reads of an experiment config."""

    def __init__(self, spec) -> None:
        self.session = spec


def _jsonable(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _cell(m: dict | None, key: str = "rmse") -> str:
    if not m or m.get(key) is None:
        return "–"
    return f"{m[key]:.2f}"


def render_table(results: dict[str, Any]) -> str:
    """The Markdown table of a study's results (RMSE, MAE and bias in mm/h; the share kept below
    the first cutoff)."""
    lines = [f"# {results['title']}", "",
             "RMSE, MAE and bias (mean prediction - target) in mm/h against the disdrometer target; in brackets "
             "against the true rate in the lidar's volume (the simulator's truth channel); floor: the target's own "
             "RMS error against the truth.", "",
             "| trained on | features | evaluated on | split | n | RMSE (truth) | MAE (truth) | bias (truth) | "
             "floor | RMSE < 25 % (kept) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in results["runs"]:
        for ev, e in row["evaluations"].items():
            for split in (("val",) if e["seen_in_training"] else ("all", "val")):
                m, tr = e[split]["metrics"], e[split].get("truth")
                c = next(iter(m.get("cutoffs", {}).values()), None) or {}
                kept = "–" if c.get("rmse") is None else f"{c['rmse']:.2f} ({100 * c['retention']:.1f} %)"
                floor = (e[split].get("reference") or {}).get("floor_rmse")

                def both(key: str, m=m, tr=tr) -> str:
                    return _cell(m, key) + (f" ({_cell(tr, key)})" if tr else "")

                lines.append(f"| {' + '.join(row['train'])} | {row['feature_set']} | {ev} | {split} | {m['n']} | "
                             f"{both('rmse')} | {both('mae')} | {both('bias')} | "
                             f"{'–' if floor is None else f'{floor:.2f}'} | {kept} |")
    lines += ["", "Sessions: " + "; ".join(
        f"{k}: sensor {v['sensor']}, " + ", ".join(f"{fs} {w['train']}/{w['val']} train/val windows"
                                                    for fs, w in v.get("windows", {}).items())
        + (f", {v['mean_points_per_frame']:.0f} noise points per frame" if "mean_points_per_frame" in v else "")
        for k, v in results["sessions"].items()), ""]
    return "\n".join(lines) + "\n"
