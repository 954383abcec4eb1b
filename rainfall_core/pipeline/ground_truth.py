"""A recording's ground truth: the disdrometer readings (log or topic), centred, and the kept ranges.

The readings come from the session's disdrometer CSV when it has one, else from the bag's
disdrometer topic; each reading's time is moved to the middle of the interval it integrates
(:func:`~rainfall_core.preprocess.ground_truth.centre_readings`). The filtered readings
(:func:`~rainfall_core.preprocess.ground_truth.filter_ground_truth`: per segment, smoothed and
trimmed) give the kept time ranges: the only frames a problem file uses.
"""

from __future__ import annotations

import numpy as np

from rainfall_core.errors import BagError, ConfigError
from rainfall_core.io.bags import read_float_topic
from rainfall_core.io.disdrometer import read_disdrometer_csv
from rainfall_core.io.session import Recording, Session
from rainfall_core.preprocess.ground_truth import centre_readings, filter_ground_truth


def ground_truth_for(session: Session, rec: Recording) -> tuple[np.ndarray, np.ndarray, str]:
    """(t_s, rate_mmh, source name) of the disdrometer for ``rec``: the CSV if given, else the topic;
    each reading's time centred on the interval it integrates (the manifest's ``[disdrometer]
    stamp`` and ``interval_s``, :func:`~rainfall_core.preprocess.ground_truth.centre_readings`)."""
    t, r, source = _raw_ground_truth(session, rec)
    d = session.disdrometer
    return centre_readings(t, d.stamp, d.interval_s), r, source


def _raw_ground_truth(session: Session, rec: Recording) -> tuple[np.ndarray, np.ndarray, str]:
    d = session.disdrometer
    if d.csv is not None:
        t, r = read_disdrometer_csv(d.csv, d.time_column, d.rate_column)
        return t, r, str(d.csv)
    topic = session.topics.disdrometer
    if topic is None:  # the manifest check demands a CSV or a topic
        raise ConfigError(f"{session.manifest_path}: no disdrometer log: give [disdrometer].csv or "
                          "[topics].disdrometer")
    t, r = read_float_topic(rec.bag, topic)
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise BagError(f"{rec.bag}: topic {session.topics.disdrometer} message #{k}: time does not increase "
                       "(duplicate or unsorted disdrometer messages)")
    return t, r, f"{rec.bag} topic {session.topics.disdrometer}"


def kept_ranges(session: Session, rec: Recording) -> list[tuple[float, float]]:
    """The time ranges (unix s, closed) of ``rec`` with ground truth: the only frames a problem uses."""
    gt_t, gt_r, source = ground_truth_for(session, rec)
    return filter_ground_truth(gt_t, gt_r, session.segments_of(rec.name), where=source).kept_ranges_s
