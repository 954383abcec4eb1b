"""What a simulated session will give a dataset, known before any frame is simulated.

:func:`planned_check` writes the disdrometer log and the manifest a preset's session would hold
into a temporary folder and runs the session checks (:func:`rainfall_core.session_checks.check_session`)
on the frame times of its plan: how many training and validation windows each split gets after
the ground truth's trim. ``rainfall simulate`` prints its warnings before the long write, so that a
preset with segments too short for the trim (5 s segments lose every reading) is said at once,
not after writing a session that ``rainfall features`` then refuses.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from rainfall_core.errors import DataError
from rainfall_core.preprocess.ground_truth import TRIM as TRIM_READINGS
from rainfall_core.session_checks import SessionCheck
from rainfall_core.simulation.preset import SimPreset

__all__ = ["planned_check"]


def planned_check(preset: SimPreset, *, duration_s: float | None = None, step_s: float | None = None) -> SessionCheck:
    """The session checks of the session ``preset`` would write, at the dataset defaults (or the
    given window length and step). Reads and writes no bag; takes a fraction of a second."""
    from rainfall_core.dataset import DatasetConfig
    from rainfall_core.io.session import DisdrometerSource, Recording, Session, Topics
    from rainfall_core.session_checks import check_session
    from rainfall_core.simulation.disdrometer import RATE_COLUMN, TIME_COLUMN, write_disdrometer_csv
    from rainfall_core.simulation.session import frame_times, manifest_segments, plan_session, session_rain

    plans = plan_session(preset)
    _, (log_t, log_rate), _ = session_rain(preset, plans)
    f_hz = preset.sensor.frame_rate_hz
    import numpy as np

    times = {p.spec.name: np.concatenate([frame_times(s, f_hz) for s in p.segments]) for p in plans}
    with tempfile.TemporaryDirectory(prefix="rainfall-preflight-") as tmp:
        root = Path(tmp)
        write_disdrometer_csv(root / "disdrometer.csv", log_t, log_rate)
        segments, validation = manifest_segments(preset, [s for p in plans for s in p.segments])
        session = Session(root=root, name=preset.name, sensor=preset.sensor.name, frame_rate_hz=f_hz,
                          topics=Topics(cloud="/planned"),
                          disdrometer=DisdrometerSource(csv=root / "disdrometer.csv", time_column=TIME_COLUMN,
                                                        rate_column=RATE_COLUMN),
                          recordings=tuple(Recording(name=p.spec.name, bag=root / p.spec.name, platform=p.spec.platform)
                                           for p in plans),
                          segments=tuple(segments), validation=tuple(validation),
                          manifest=Path(preset.source or preset.name))
        overrides: dict[str, Any] = {k: v for k, v in (("duration_s", duration_s), ("step_s", step_s)) if v is not None}
        try:
            return check_session(DatasetConfig.from_session(session, **overrides), frame_times=times)
        except DataError:  # the filter's own message names the temporary log: say it for the preset
            interval = preset.disdrometer.interval_s
            raise DataError(f"{preset.source or preset.name}: the session would keep no ground truth: the filter "
                            f"trims {TRIM_READINGS} disdrometer readings ({TRIM_READINGS * interval:g} s) at each "
                            f"end of a segment, so every segment needs more than {2 * TRIM_READINGS * interval:g} s "
                            f"(its segments: {', '.join(f'{d:g} s' for d in _durations(plans))})") from None


def _durations(plans) -> list[float]:
    return sorted({round(s.end_s - s.start_s, 3) for p in plans for s in p.segments})
