"""The regression problem of a dataset: its windows split into training and validation rows.

:func:`build_problem` featurizes the frames of the ground truth's kept ranges of each recording
(:mod:`rainfall_core.pipeline.feature_build`, cached), aligns the ground truth
(:mod:`rainfall_core.pipeline.frame_tables`), windows the tables
(:mod:`rainfall_core.pipeline.windows`) and writes the rows of both splits into a
:class:`~rainfall_core.problem.RegressionProblem`: ``X`` (N, 2K) window features, ``y`` (N,)
targets (mm/h), window centres (unix s), source recordings, segment groups, and, when the
session has them, each window's true rate (mm/h) and its target's counting noise (sd, mm/h).
The metadata carries what a tolerant build lost and the all-zero-features warning.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import DataError
from rainfall_core.features.windows import Windows, mean_over_windows
from rainfall_core.io.session import Recording, Session
from rainfall_core.pipeline.empty_features import empty_features_warning
from rainfall_core.pipeline.feature_build import featurize_recordings
from rainfall_core.pipeline.frame_tables import SPLIT_TRAIN, SPLIT_VAL, FrameTable, table_of
from rainfall_core.pipeline.ground_truth import ground_truth_for, kept_ranges
from rainfall_core.pipeline.sources import source_topic
from rainfall_core.pipeline.windows import table_windows
from rainfall_core.preprocess.ground_truth import filter_ground_truth
from rainfall_core.problem import RegressionProblem, make_problem
from rainfall_core.progress import ProgressArg


def build_problem(cfg: DatasetConfig, *, progress: ProgressArg = True, scheduler: Any = None,
                  workers: int | None = None) -> RegressionProblem:
    """The regression problem of ``cfg``.

    Training windows come from the segments outside the validation ranges; validation windows
    only from inside them; no window spans both. Window rows are in manifest recording order,
    then time order.
    """
    session = cfg.session
    if session.truth_csv is not None:  # before any long work: the truth must cover the frames used
        from rainfall_core.io.truth import truth_at

        for name in cfg.recordings:
            ends = np.asarray(kept_ranges(session, session.recording(name)), dtype=np.float64).ravel()
            truth_at(session.truth_csv, ends, recording=name)
    arrays = featurize_recordings(cfg, progress=progress, scheduler=scheduler, workers=workers, kept_only=True)
    metadata = _loss_metadata(cfg, arrays)
    empty = empty_features_warning(cfg, {name: arrays[name]["n_points"] for name in cfg.recordings})
    if empty:
        metadata["warnings"] = [empty]
    parts: dict[int, dict[str, list]] = {s: {"X": [], "y": [], "t": [], "src": [], "grp": [], "truth": [],
                                             "noise": []} for s in (SPLIT_TRAIN, SPLIT_VAL)}
    has_truth = session.truth_csv is not None
    particles = None if has_truth else _particle_counts(session)
    for name in cfg.recordings:
        table = table_of(session, session.recording(name), cfg, arrays[name])
        w = table_windows(table, cfg)
        split = w.group % 2
        if table.truth_mmh is not None:  # the same windows as y: the mean over each window's frames
            truth = mean_over_windows(table.truth_mmh, w.start, cfg.frames_per_window)
        if particles is not None:
            noise = _target_noise(session, session.recording(name), cfg, table, w, particles)
        for s in (SPLIT_TRAIN, SPLIT_VAL):
            m = split == s
            parts[s]["X"].append(w.X[m])
            parts[s]["y"].append(w.y[m])
            if table.truth_mmh is not None:
                parts[s]["truth"].append(truth[m])
            if particles is not None:
                parts[s]["noise"].append(noise[m])
            parts[s]["t"].append(w.t_s[m])
            parts[s]["src"].append(np.full(int(m.sum()), name))
            # Group id "<recording>:<k>": the k-th kept constant-rate segment (model selection
            # holds out whole segments: their windows overlap and share the rain).
            parts[s]["grp"].append(np.array([f"{name}:{k}" for k in w.group[m] // 2], dtype=str))
    names = cfg.feature_names

    def cat(s: int, k: str) -> np.ndarray:
        a = parts[s][k]
        if k == "X":
            return np.vstack(a) if a else np.zeros((0, len(names)))
        return np.concatenate(a) if a else np.zeros(0)

    if len(cat(SPLIT_TRAIN, "y")) == 0:
        raise DataError(f"{session.root}: no training window of {cfg.duration_s} s fits in the kept parts of "
                        f"the segments of {', '.join(cfg.recordings)} (segments too short for the duration, or "
                        "covered by validation ranges?)")
    return make_problem(cat(SPLIT_TRAIN, "X"), cat(SPLIT_TRAIN, "y"), cat(SPLIT_VAL, "X"), cat(SPLIT_VAL, "y"), names,
                        t_train=cat(SPLIT_TRAIN, "t"), t_val=cat(SPLIT_VAL, "t"),
                        source_train=cat(SPLIT_TRAIN, "src").astype(str),
                        source_val=cat(SPLIT_VAL, "src").astype(str), group_train=cat(SPLIT_TRAIN, "grp").astype(str),
                        group_val=cat(SPLIT_VAL, "grp").astype(str),
                        truth_train=cat(SPLIT_TRAIN, "truth") if has_truth else None,
                        truth_val=cat(SPLIT_VAL, "truth") if has_truth else None,
                        target_noise_train=cat(SPLIT_TRAIN, "noise") if particles is not None else None,
                        target_noise_val=cat(SPLIT_VAL, "noise") if particles is not None else None,
                        origin=str(session.root), metadata=metadata)


def _particle_counts(session: Session) -> np.ndarray | None:
    """The disdrometer log's particle counts (Parsivel field 11), when it is a telegram log that
    has them for every reading; else None."""
    from rainfall_core.preprocess.counting_noise import telegram_particle_counts

    d = session.disdrometer
    return telegram_particle_counts(d.csv) if d.csv is not None else None


def _target_noise(session: Session, rec: Recording, cfg: DatasetConfig, table: FrameTable, w: Windows,
                  particles: np.ndarray) -> np.ndarray:
    """(N,) standard deviation of each window's target (mm/h) from the disdrometer's counting noise,
    carried through the same chain as the targets (:mod:`rainfall_core.preprocess.counting_noise`)."""
    from rainfall_core.preprocess.counting_noise import reading_noise_sd, window_target_noise

    t, r, source = ground_truth_for(session, rec)
    if len(particles) != len(t):
        raise DataError(f"{source}: {len(particles)} particle counts for {len(t)} readings")
    segments = session.segments_of(rec.name)

    def targets(readings: np.ndarray) -> np.ndarray:
        rate, _ = filter_ground_truth(t, readings, segments, where=source).at(table.t_s)
        return mean_over_windows(rate, w.start, cfg.frames_per_window)

    seed = int(hashlib.sha256(rec.name.encode()).hexdigest()[:8], 16)
    return window_target_noise(t, r, reading_noise_sd(r, particles), targets, seed=seed)


def _loss_metadata(cfg: DatasetConfig, arrays: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """``{"partial": {...}}`` when a tolerant build (``allow_partial``) skipped messages, else ``{}``.

    Per recording: messages the index lists that could not be read (``lost_messages``), the
    messages read, the lost fraction and where (``notes``, one line per damaged place);
    ``background_lost_messages``: those the ``background`` mode's occupancy pass could not read
    (its static voxels come from the other frames; its notes start "background occupancy pass").
    """
    recs = {}
    for name in cfg.recordings:
        a = arrays[name]
        if "lost" not in a:
            continue
        lost, read = int(a["lost"]), int(a["messages"])
        recs[name] = {"bag": str(cfg.session.recording(name).bag), "topic": source_topic(cfg.session, cfg.noise),
                      "lost_messages": lost, "read_messages": read,
                      "lost_fraction": lost / max(lost + read, 1),
                      "notes": [str(n) for n in a["loss_notes"]]}
        if cfg.noise.mode == "background":
            recs[name]["background_lost_messages"] = int(a.get("background_lost", 0))
    if not recs:
        return {}
    partial: dict[str, Any] = {"lost_messages": sum(r["lost_messages"] for r in recs.values()), "recordings": recs}
    if cfg.noise.mode == "background":
        partial["background_lost_messages"] = sum(r["background_lost_messages"] for r in recs.values())
    return {"partial": partial}
