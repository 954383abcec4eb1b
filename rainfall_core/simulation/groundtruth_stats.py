"""Statistics of the simulated ground truth, computed without simulating lidar frames.

:func:`filtered_trace_change_mmh` runs a preset's rate schedule and disdrometer log through the
same Savitzky-Golay filter and trim as ``rainfall_core.preprocess.ground_truth`` and returns the
mean absolute change of the filtered trace between consecutive readings, per nominal rate: the
figure the paper quotes for its facility (3.5 mm/h between 10 s readings at 15-50 mm/h). The
calibration of the schedule's fluctuation defaults uses it (see ``schedule``'s docstring).
"""

from __future__ import annotations

import numpy as np

from rainfall_core.io.session import Segment
from rainfall_core.preprocess.ground_truth import filter_ground_truth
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


def filtered_trace_change_mmh(preset: SimPreset, seeds: range | list[int]) -> dict[float, float]:
    """Mean |change| (mm/h) of the filtered, trimmed disdrometer trace between consecutive
    readings, per nominal rate, pooled over ``seeds``."""
    diffs: dict[float, list[np.ndarray]] = {}
    for seed in seeds:
        _, t, r, segs = simulated_ground_truth(preset, int(seed))
        manifest = [Segment(recording=s.recording, start_s=s.start_s, end_s=s.end_s, name=s.name,
                            nominal_rate_mmh=s.rate_mmh) for s in segs]
        gt = filter_ground_truth(t, r, manifest)
        for piece in gt.pieces:
            diffs.setdefault(float(piece.segment.nominal_rate_mmh), []).append(np.abs(np.diff(piece.rate_mmh)))
    return {rate: float(np.concatenate(d).mean()) for rate, d in sorted(diffs.items())}
