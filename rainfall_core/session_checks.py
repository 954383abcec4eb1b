"""Session checks: what a dataset will get from a session before any feature is computed.

:func:`check_session` answers, per recording, the questions whose wrong answers otherwise show up
only as an empty split after a long feature build: which segments the manifest declares, which
validation ranges, which parts of each segment the ground truth keeps after its trim (the
Savitzky-Golay filter's edge samples are dropped), and how many training and validation windows
each split will get under the dataset's window length and step. The windows are counted by the
same rule as :func:`rainfall_core.pipeline.build_problem` (windows of ``J`` frames, step ``S``,
within one kept segment piece and one split, no frame gap) on the frame times of the bag index
(bag times; the problem uses the header stamps, which agree to a frame on recorded data).

Warnings (one line each, naming the manifest) are raised for a split that comes out empty, a
validation range that lies in the ground-truth trim or outside the kept parts, a segment whose
ground truth is trimmed away entirely, and a recording with no window at all. ``rainfall
inspect SESSION`` prints the report, ``rainfall features`` and ``rainfall serve`` print its
warnings, the page shows them (``GET /api/sessions/{sid}`` ``warnings``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import BagError

SPLITS = ("train", "val")


@dataclass(frozen=True)
class SegmentCheck:
    """One declared segment: its range (unix s) and the part the ground truth keeps (None: none)."""

    name: str
    start_s: float
    end_s: float
    nominal_rate_mmh: float | None
    kept_s: tuple[float, float] | None


@dataclass(frozen=True)
class RecordingCheck:
    """What one recording contributes. ``windows``: {"train": n, "val": n}."""

    recording: str
    frames: int
    segments: tuple[SegmentCheck, ...]
    validation: tuple[tuple[str, float, float], ...]  # (name, start_s, end_s)
    kept_s: tuple[tuple[float, float], ...]
    windows: dict[str, int]
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class SessionCheck:
    """The checks of a session under one dataset setting (window length, step, recordings)."""

    manifest: Path
    duration_s: float
    step_s: float
    recordings: tuple[RecordingCheck, ...]
    warnings: tuple[str, ...] = field(default=())
    #: The warnings about damaged bags (also in ``warnings``): a feature build reports the damage
    #: itself (its error, or the loss of ``--allow-partial``), so it leaves these out.
    damage: tuple[str, ...] = field(default=())

    @property
    def build_warnings(self) -> tuple[str, ...]:
        """The warnings worth printing before a feature build (``warnings`` without ``damage``)."""
        return tuple(w for w in self.warnings if w not in self.damage)

    @property
    def windows(self) -> dict[str, int]:
        """Windows per split over every checked recording."""
        return {s: sum(r.windows[s] for r in self.recordings) for s in SPLITS}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (times in unix s)."""
        return {
            "manifest": str(self.manifest), "duration_s": self.duration_s, "step_s": self.step_s,
            "windows": self.windows, "warnings": list(self.warnings),
            "recordings": [{
                "recording": r.recording, "frames": r.frames, "windows": dict(r.windows),
                "segments": [{"name": s.name, "start_s": s.start_s, "end_s": s.end_s,
                              "nominal_rate_mmh": s.nominal_rate_mmh,
                              "kept_s": list(s.kept_s) if s.kept_s else None} for s in r.segments],
                "validation": [{"name": n, "start_s": a, "end_s": b} for n, a, b in r.validation],
                "kept_s": [list(k) for k in r.kept_s], "warnings": list(r.warnings)}
                for r in self.recordings],
        }


def check_session(cfg: Any, frame_times: dict[str, np.ndarray] | None = None) -> SessionCheck:
    """The checks of ``cfg`` (a :class:`rainfall_core.dataset.DatasetConfig`): its session's
    recordings under its window length and step. Reads the disdrometer log and each bag's index
    (no point is decoded); ``frame_times`` (unix s per recording) replaces the bags' indexes (a
    session not written yet: :func:`rainfall_core.simulation.preflight.planned_check`)."""
    from rainfall_core.features.windows import compute_windows
    from rainfall_core.pipeline import SPLIT_VAL, frame_times_ns, ground_truth_for
    from rainfall_core.preprocess import filter_ground_truth

    session = cfg.session
    manifest = session.manifest_path
    J, S = cfg.frames_per_window, cfg.step_frames
    checks, warnings, damage = [], [], []
    for name in cfg.recordings:
        rec = session.recording(name)
        gt_t, gt_r, source = ground_truth_for(session, rec)
        segments = session.segments_of(name)
        gt = filter_ground_truth(gt_t, gt_r, segments, where=source)
        kept_by_segment = {p.segment: (p.start_s, p.end_s) for p in gt.pieces}
        seg_checks = tuple(SegmentCheck(s.name or f"{s.start_s:.0f}", s.start_s, s.end_s, s.nominal_rate_mmh,
                                        kept_by_segment.get(s)) for s in segments)
        kept = tuple((float(a), float(b)) for a, b in gt.kept_ranges_s)
        rec_warnings = []
        try:
            t = (np.asarray(frame_times[name], dtype=np.float64) if frame_times is not None
                 else np.asarray(frame_times_ns(session, rec, cfg), dtype=np.float64) / 1e9)
        except BagError as exc:
            # A damaged bag: count on the nominal frame times of the segments (the feature build
            # reports the damage itself, and --allow-partial may still read past it).
            rec_warnings.append(f"{exc}; windows counted at {session.frame_rate_hz:g} Hz over the segments instead")
            damage.append(rec_warnings[-1])
            dt = 1.0 / session.frame_rate_hz
            t = np.concatenate([np.arange(s.start_s, s.end_s, dt) for s in segments]) if segments else np.zeros(0)
        rate, valid = gt.at(t)
        split = np.zeros(len(t), np.int64)
        validation = session.validation_of(name)
        for v in validation:
            split[(t >= v.start_s) & (t <= v.end_s)] = SPLIT_VAL
        group = gt.segment_index(t) * 2 + split
        w = compute_windows(np.zeros((len(t), 1)), t, np.where(valid, rate, np.nan), frames_per_window=J,
                            step_frames=S, group=group, max_gap_s=1.5 / session.frame_rate_hz)
        n_val = int(np.count_nonzero(w.group % 2 == SPLIT_VAL))
        windows = {"train": int(len(w.group)) - n_val, "val": n_val}
        for s in seg_checks:
            if s.kept_s is None:
                rec_warnings.append(f"{manifest}: segment '{s.name}' of recording '{name}' keeps no ground truth "
                                    f"after the trim ({s.end_s - s.start_s:.0f} s long): it gives no windows")
        for v in validation:
            overlap = sum(max(0.0, min(b, v.end_s) - max(a, v.start_s)) for a, b in kept)
            if overlap < cfg.duration_s:
                label = v.name or f"{v.start_s}..{v.end_s}"
                rec_warnings.append(f"{manifest}: validation range '{label}' of recording '{name}' "
                                    f"({v.start_s:.1f}..{v.end_s:.1f}) lies in the ground-truth trim "
                                    f"({overlap:.1f} s kept, a window needs {cfg.duration_s:g} s): "
                                    "no validation window comes from it")
        if windows["train"] + windows["val"] == 0:
            rec_warnings.append(f"{manifest}: recording '{name}' gives no window ({len(t)} frames, "
                                f"{len(kept)} kept parts, windows of {cfg.duration_s:g} s)")
        checks.append(RecordingCheck(recording=name, frames=len(t), segments=seg_checks,
                                     validation=tuple((v.name, v.start_s, v.end_s) for v in validation),
                                     kept_s=kept, windows=windows, warnings=tuple(rec_warnings)))
        warnings.extend(rec_warnings)
    result = SessionCheck(manifest=manifest, duration_s=cfg.duration_s, step_s=cfg.step_s,
                          recordings=tuple(checks))
    totals = result.windows
    for split_name, what in (("train", "training"), ("val", "validation")):
        if totals[split_name] == 0:
            none_declared = split_name == "val" and not session.validation
            why = " (the manifest declares no [[validation]] range)" if none_declared else ""
            warnings.append(f"{manifest}: the {what} split is empty: 0 {what} windows of {cfg.duration_s:g} s{why}")
    return SessionCheck(manifest=manifest, duration_s=cfg.duration_s, step_s=cfg.step_s,
                        recordings=tuple(checks), warnings=tuple(warnings), damage=tuple(damage))


def format_check(check: SessionCheck) -> str:
    """The human-readable report ``rainfall inspect SESSION`` prints."""
    from datetime import UTC, datetime

    def clock(t: float) -> str:
        return datetime.fromtimestamp(t, tz=UTC).strftime("%H:%M:%S")

    def span(a: float, b: float) -> str:
        return f"{clock(a)}..{clock(b)} ({b - a:.0f} s)"

    lines = [f"dataset checks ({check.manifest}; windows of {check.duration_s:g} s every {check.step_s:g} s):"]
    for r in check.recordings:
        lines.append(f"  recording '{r.recording}': {r.frames} frames; windows: {r.windows['train']} training, "
                     f"{r.windows['val']} validation")
        for s in r.segments:
            rate = f"{s.nominal_rate_mmh:g} mm/h" if s.nominal_rate_mmh is not None else "rate not declared"
            kept = span(*s.kept_s) if s.kept_s else "nothing (trimmed away)"
            lines.append(f"    segment {s.name:<18} {span(s.start_s, s.end_s)}  {rate:<10} kept {kept}")
        for name, a, b in r.validation:
            lines.append(f"    validation {name or '':<15} {span(a, b)}")
        if not r.validation:
            lines.append("    validation: none declared")
    totals = check.windows
    lines.append(f"  total: {totals['train']} training and {totals['val']} validation windows")
    lines += [f"  warning: {w}" for w in check.warnings]
    return "\n".join(lines)
