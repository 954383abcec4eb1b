"""Which echoes of a beam become points: strongest, last, or dual (strongest and last).

Velodyne dual-return logic: report the strongest and the last echo; when the strongest is also
the last, report the second strongest in its place, so a weak drop echo in front of a wall
survives. Single-return modes keep one echo per beam, so in ``strongest`` mode a drop in front of a
bright wall is lost, and in ``last`` mode every drop with something behind it is lost.

Two echoes of one pulse closer than the sensor's separation (1 m on the VLS-128: "the sensor
records both returns only when the separation between the two objects is one meter or more",
manual 6.2.3) are one return: the weaker one is not reported (:func:`merge_close_echoes`).

``return_type`` codes written in the point field: 1 strongest, 2 last, 3 strongest and last (the
only or the dominant echo), 4 second strongest (dual mode).
"""

from __future__ import annotations

import numpy as np

RT_STRONGEST = 1
RT_LAST = 2
RT_BOTH = 3
RT_SECOND = 4


def single_echo_type(mode: str) -> int:
    """``return_type`` of a beam holding exactly one echo."""
    return {"strongest": RT_STRONGEST, "last": RT_LAST}.get(mode, RT_BOTH)


def merge_close_echoes(beam: np.ndarray, range_m: np.ndarray, power: np.ndarray, separation_m: float
                       ) -> np.ndarray:
    """(E,) bool: the echoes that stay separate returns, i.e. all but those within
    ``separation_m`` of a stronger kept echo of the same beam (the receiver sees one pulse there).

    Beams with two echoes (a drop in front of a surface: nearly all of them) are decided at once;
    the few with more are walked strongest first.
    """
    n = len(beam)
    keep = np.ones(n, dtype=bool)
    if n < 2 or separation_m <= 0:
        return keep
    order = np.lexsort((-power, beam))
    b = beam[order]
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    sizes = np.diff(np.r_[starts, n])
    pairs = starts[sizes == 2]
    strong, weak = order[pairs], order[pairs + 1]
    keep[weak[np.abs(range_m[weak] - range_m[strong]) < separation_m]] = False
    for s, k in zip(starts[sizes > 2], sizes[sizes > 2]):
        idx = order[s:s + k]  # strongest first
        for j in range(1, k):
            if np.any(keep[idx[:j]] & (np.abs(range_m[idx[:j]] - range_m[idx[j]]) < separation_m)):
                keep[idx[j]] = False
    return keep


def select_returns(beam: np.ndarray, range_m: np.ndarray, power: np.ndarray, mode: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pick the reported echoes among candidate echoes of several beams.

    Args:
        beam: (E,) beam id of each echo.
        range_m: (E,) echo range.
        power: (E,) received power.
        mode: ``strongest``, ``last`` or ``dual``.

    Returns:
        keep (K,) indices into the echo arrays, return_type (K,) uint8.
    """
    n = len(beam)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8)
    by_power = np.lexsort((-power, beam))
    sorted_beam = beam[by_power]
    starts = np.flatnonzero(np.r_[True, sorted_beam[1:] != sorted_beam[:-1]])
    sizes = np.diff(np.r_[starts, n])
    strongest = by_power[starts]
    by_range = np.lexsort((-range_m, beam))
    last = by_range[starts]  # same beam grouping, so the same group starts
    if mode == "strongest":
        return strongest, np.full(len(strongest), RT_STRONGEST, dtype=np.uint8)
    if mode == "last":
        return last, np.full(len(last), RT_LAST, dtype=np.uint8)
    same = strongest == last
    keep = [strongest[~same], last[~same], strongest[same]]
    types = [np.full((~same).sum(), RT_STRONGEST), np.full((~same).sum(), RT_LAST), np.full(same.sum(), RT_BOTH)]
    second_ok = same & (sizes >= 2)
    keep.append(by_power[starts[second_ok] + 1])
    types.append(np.full(second_ok.sum(), RT_SECOND))
    return np.concatenate(keep), np.concatenate(types).astype(np.uint8)
