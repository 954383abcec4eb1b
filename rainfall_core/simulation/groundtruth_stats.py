"""Statistics of the simulated ground truth, computed without simulating lidar frames.

Both run a preset's rate schedule and disdrometer log through the same Savitzky-Golay filter and
trim as ``rainfall_core.preprocess.ground_truth``:

* :func:`filtered_trace_change_mmh`: the mean absolute change of the filtered trace between
  consecutive readings, per nominal rate: the figure the paper quotes for its facility
  (3.5 mm/h between 10 s readings at 15-50 mm/h);
* :func:`ground_truth_floor_mmh`: the RMS difference between a window's target (the mean of the
  filtered trace interpolated to the window's frames, exactly as ``build_problem`` computes it)
  and the mean rate in the lidar's volume over the same frames, as the disdrometer would read
  it without noise (its systematic overestimation applied: a fixed bias is learnable from the
  data, noise is not): the error no estimator working from the lidar alone can go below. The
  paper's model reaches ~2.4-3.5 mm/h, which implies a floor below ~2.5 mm/h in its hall.

The calibration of the schedule's fluctuation defaults uses both (see ``schedule``'s docstring).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rainfall_core.features.windows import compute_windows
from rainfall_core.io.session import Segment
from rainfall_core.preprocess.ground_truth import centre_readings, filter_ground_truth
from rainfall_core.simulation.disdrometer import disdrometer_log
from rainfall_core.simulation.preset import SimPreset
from rainfall_core.simulation.schedule import RateSchedule
from rainfall_core.simulation.session import plan_session


def simulated_ground_truth(preset: SimPreset, seed: int) -> tuple[RateSchedule, np.ndarray, np.ndarray, list]:
    """(schedule, reading times (K,), readings (K,) mm/h, timed segments) of ``preset`` under ``seed``.

    Uses the same seed streams as :func:`rainfall_core.simulation.simulate_session`, so the log
    equals the ``disdrometer.csv`` the session would hold.
    """
    segs = [s for p in plan_session(preset) for s in p.segments]
    seq_sched, seq_disdro, *_ = np.random.SeedSequence(seed).spawn(2 + len(preset.recordings))
    fl = preset.fluctuation
    schedule = RateSchedule(segs, np.random.default_rng(seq_sched), transition_s=preset.transition_s,
                            fluctuation_rel=fl.fluctuation_rel, fluctuation_time_s=fl.fluctuation_time_s,
                            local_fluctuation_rel=fl.local_fluctuation_rel,
                            local_fluctuation_time_s=fl.local_fluctuation_time_s)
    t, r = disdrometer_log(preset.disdrometer, schedule, segs[0].settle_start_s, segs[-1].end_s,
                           np.random.default_rng(seq_disdro))
    return schedule, t, r, segs


def _filtered(preset: SimPreset, seed: int, centre: bool = True):
    schedule, t, r, segs = simulated_ground_truth(preset, int(seed))
    if centre:  # as the pipeline does: each reading centred on its interval before filtering
        t = centre_readings(t, preset.disdrometer.stamp, preset.disdrometer.interval_s)
    manifest = [Segment(recording=s.recording, start_s=s.start_s, end_s=s.end_s, name=s.name,
                        nominal_rate_mmh=s.rate_mmh) for s in segs]
    return schedule, filter_ground_truth(t, r, manifest)


def filtered_trace_change_mmh(preset: SimPreset, seeds: range | list[int]) -> dict[float, float]:
    """Mean |change| (mm/h) of the filtered, trimmed disdrometer trace between consecutive
    readings, per nominal rate, pooled over ``seeds``."""
    diffs: dict[float, list[np.ndarray]] = {}
    for seed in seeds:
        _, gt = _filtered(preset, seed)
        for piece in gt.pieces:
            diffs.setdefault(float(piece.segment.nominal_rate_mmh), []).append(np.abs(np.diff(piece.rate_mmh)))
    return {rate: float(np.concatenate(d).mean()) for rate, d in sorted(diffs.items())}


def segment_mean_rates(preset: SimPreset, seeds: range | list[int]) -> dict[float, list[float]]:
    """Per nominal rate, the mean true rate in the lidar's volume over each recorded segment (mm/h),
    one value per segment and seed: how well the facility keeps its set points."""
    out: dict[float, list[float]] = {}
    rate_hz = float(preset.sensor.frame_rate_hz)
    for seed in seeds:
        schedule, _, _, segs = simulated_ground_truth(preset, int(seed))
        for s in segs:
            t = np.arange(s.start_s, s.end_s, 1.0 / rate_hz)
            out.setdefault(float(s.rate_mmh), []).append(float(schedule.rate(t).mean()))
    return dict(sorted(out.items()))


def ground_truth_floor_mmh(preset: SimPreset, seeds: range | list[int], *, window_s: float | None = None,
                           step_s: float | None = None, centre: bool = True) -> dict[float, float]:
    """RMS (mm/h) of (window target - mean rate in the lidar's volume), per nominal rate, pooled
    over ``seeds``; windows of ``window_s`` at ``step_s`` (default: the pipeline's dataset
    defaults) over frames at the sensor's frame rate, built by the pipeline's own
    :func:`compute_windows` inside each kept piece. ``centre=False``: the readings are left where
    the logger stamped them (the lag the pipeline removes)."""
    from rainfall_core import settings as dataset_settings

    window_s = dataset_settings.DURATION_S.default if window_s is None else window_s
    step_s = dataset_settings.STEP_S.default if step_s is None else step_s
    rate_hz = float(preset.sensor.frame_rate_hz)
    J = max(int(round(window_s * rate_hz)), 1)
    S = max(int(round(step_s * rate_hz)), 1)
    sq: dict[float, list[np.ndarray]] = {}
    for seed in seeds:
        schedule, gt = _filtered(preset, seed, centre)
        for piece in gt.pieces:
            t = np.arange(piece.start_s, piece.end_s, 1.0 / rate_hz)
            target, _ = gt.at(t)
            lidar = schedule.rate(t)
            lidar = lidar * (1.0 + preset.disdrometer.bias(lidar))
            w = compute_windows(lidar[:, None], t, target, frames_per_window=J, step_frames=S)
            sq.setdefault(float(piece.segment.nominal_rate_mmh), []).append((w.y - w.X[:, 0]) ** 2)
    return {rate: float(np.sqrt(np.concatenate(d).mean())) for rate, d in sorted(sq.items())}


def session_facts(session_dir) -> dict[float, dict[str, Any]]:
    """The ground-truth figures of a written session (simulated, with a truth table), per nominal
    rate: ``trace_change_mmh`` (mean |change| of the pipeline's filtered trace between readings),
    ``floor_mmh`` (RMS of a window's target minus its true rate, the pipeline's windows over the
    truth table's frames), ``setpoint_mean_mmh`` (mean true rate over the segments) and
    ``segments`` (how many). Read from the files, as a user's session would be."""
    from rainfall_core.dataset import resolver_for
    from rainfall_core.io.session import load_session
    from rainfall_core.io.truth import read_truth_csv
    from rainfall_core.pipeline import ground_truth_for

    session = load_session(session_dir)
    if session.truth_csv is None:
        raise ValueError(f"{session.root}: the session has no truth table ([truth])")
    tt, lidar, _ = read_truth_csv(session.truth_csv)
    cfg = resolver_for(session).defaults
    J, S = cfg.frames_per_window, cfg.step_frames
    acc: dict[float, dict[str, list]] = {}
    for rec in session.recordings:
        t, r, source = ground_truth_for(session, rec)
        gt = filter_ground_truth(t, r, session.segments_of(rec.name), where=source)
        for piece in gt.pieces:
            rate = float(piece.segment.nominal_rate_mmh or 0.0)
            a = acc.setdefault(rate, {"change": [], "sq": [], "means": []})
            a["change"].append(np.abs(np.diff(piece.rate_mmh)))
            inside = (tt >= piece.start_s) & (tt <= piece.end_s)
            frames_t = tt[inside]
            target, _ = gt.at(frames_t)
            w = compute_windows(lidar[inside][:, None], frames_t, target, frames_per_window=J, step_frames=S)
            a["sq"].append((w.y - w.X[:, 0]) ** 2)
        for seg in session.segments_of(rec.name):
            inside = (tt >= seg.start_s) & (tt < seg.end_s)
            if inside.any():
                acc.setdefault(float(seg.nominal_rate_mmh or 0.0), {"change": [], "sq": [], "means": []})[
                    "means"].append(float(lidar[inside].mean()))
    return {rate: {"trace_change_mmh": float(np.concatenate(a["change"]).mean()) if a["change"] else float("nan"),
                   "floor_mmh": float(np.sqrt(np.concatenate(a["sq"]).mean())) if a["sq"] else float("nan"),
                   "setpoint_mean_mmh": float(np.mean(a["means"])) if a["means"] else float("nan"),
                   "segment_means_mmh": [float(m) for m in a["means"]], "segments": len(a["means"])}
            for rate, a in sorted(acc.items())}
