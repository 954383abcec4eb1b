"""Session directories and their manifest, ``session.toml``.

A session directory is what the simulator writes and what a user assembles from real
recordings: one or more bags, a disdrometer log (CSV and/or a bag topic), optionally a static map,
and a manifest naming topics, constant-rate segments and validation segments. Paths in the
manifest are relative to the session directory. Times are unix seconds (float).

Example::

    format = "lidar-rainfall-session"
    version = 1
    name = "facility-2026-03-04"
    sensor = "vls128"            # a preset name or free text
    frame_rate_hz = 10.0

    [topics]
    cloud = "/sensing/lidar/points"        # the raw cloud (required)
    noise = "/sensing/lidar/rain_noise"    # optional: cloud holding only rain points
    odometry = "/localization/odometry"    # optional: nav_msgs/Odometry of the ego vehicle
    disdrometer = "/disdrometer/rain_rate" # optional: std_msgs/Float64 (or Float32), mm/h

    [disdrometer]
    csv = "disdrometer.csv"      # optional when [topics].disdrometer is given; may also be a log
                                 # of OTT Parsivel2 telegrams (rainfall_core.io.parsivel)
    time_column = "time"         # unix seconds or ISO 8601
    rate_column = "rain_rate_mmh"
    stamp = "end"                # each reading is stamped at the end (default), start or middle
                                 # ("mid") of its interval; it is centred before filtering
    interval_s = 10.0            # optional: the reading interval (default: median spacing)

    [truth]                      # optional (simulated sessions): the true rain rate per frame
    csv = "truth.csv"            # columns time, lidar_rate_mmh (in the lidar's volume),
                                 # disdrometer_rate_mmh (at the disdrometer)

    [features]                   # defaults for `rainfall features SESSION`; flags override
    noise = "none"               # none | label | background | map
    crop_size_m = 15.0           # also duration_s, step_s, ...: any dataset setting of
                                 # rainfall_core.settings (unset: its default)

    [[recordings]]
    name = "stationary"
    bag = "bags/stationary"      # ROS 2 bag folder (mcap or sqlite3) or ROS 1 .bag file
    platform = "stationary"      # stationary | moving

    [[segments]]                 # constant-rate segments (ground-truth trimming works per segment)
    recording = "stationary"
    name = "stationary-15"
    start_s = 1767225600.0
    end_s = 1767226200.0
    nominal_rate_mmh = 15.0      # optional

    [[validation]]               # validation windows come only from these ranges
    recording = "stationary"
    start_s = 1767225890.0
    end_s = 1767225910.0

    [vehicle]                    # optional: the vehicle body (sensor frame, m); drawn in the 3D view
    box_min_m = [-2.3, -0.9, -1.7]
    box_max_m = [2.3, 0.9, -0.1]

The ``[features]`` table is passed through as a plain dict (``Session.feature_defaults``); the
feature pipeline validates it, so this module does not need to know every feature option.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rainfall_core.config import Section, load_toml
from rainfall_core.errors import ConfigError
from rainfall_core.fileio import atomic_write_text
from rainfall_core.settings import DEFAULT_DISDROMETER_STAMP as DEFAULT_STAMP
from rainfall_core.settings import (
    DEFAULT_FRAME_RATE_HZ,
    PLATFORMS,  # re-exported: a manifest's platforms
)
from rainfall_core.settings import DISDROMETER_STAMPS as STAMPS

MANIFEST_NAME = "session.toml"
FORMAT = "lidar-rainfall-session"
VERSION = 1


@dataclass(frozen=True)
class Recording:
    """One bag. ``bag`` is an absolute path after loading."""

    name: str
    bag: Path
    platform: str = "stationary"


@dataclass(frozen=True)
class Segment:
    """A time range of one recording (a constant-rate segment or a validation range)."""

    recording: str
    start_s: float
    end_s: float
    name: str = ""
    nominal_rate_mmh: float | None = None

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s

    def contains(self, t_s: float) -> bool:
        return self.start_s <= t_s <= self.end_s


@dataclass(frozen=True)
class Topics:
    cloud: str
    noise: str | None = None
    odometry: str | None = None
    disdrometer: str | None = None


@dataclass(frozen=True)
class DisdrometerSource:
    """Where the ground truth comes from: a CSV (absolute path) and/or the topic in Topics.

    ``stamp``: where in its interval a reading is stamped (``end``, ``start`` or ``mid``);
    ``interval_s``: the reading interval (None: the median spacing of the readings)."""

    csv: Path | None = None
    time_column: str = "time"
    rate_column: str = "rain_rate_mmh"
    stamp: str = DEFAULT_STAMP
    interval_s: float | None = None


@dataclass(frozen=True)
class Vehicle:
    """The vehicle body the sensor is mounted on, as an axis-aligned box in the sensor frame (m):
    ``box_min_m`` and ``box_max_m`` (x forward, y left, z up). Only a manifest that declares one
    (``[vehicle]``) gets a vehicle drawn in the 3D view."""

    box_min_m: tuple[float, float, float]
    box_max_m: tuple[float, float, float]

    @property
    def center_m(self) -> tuple[float, float, float]:
        return tuple(0.5 * (a + b) for a, b in zip(self.box_min_m, self.box_max_m))  # type: ignore[return-value]

    @property
    def dimensions_m(self) -> tuple[float, float, float]:
        return tuple(b - a for a, b in zip(self.box_min_m, self.box_max_m))  # type: ignore[return-value]


@dataclass(frozen=True)
class Session:
    """A parsed session manifest. ``root`` is the session directory; ``manifest`` the file it was
    read from (a dataset config TOML may have another name than ``session.toml``)."""

    root: Path
    name: str
    sensor: str
    frame_rate_hz: float
    topics: Topics
    disdrometer: DisdrometerSource
    recordings: tuple[Recording, ...]
    segments: tuple[Segment, ...]
    validation: tuple[Segment, ...]
    feature_defaults: dict[str, Any] = field(default_factory=dict)
    map_file: Path | None = None
    vehicle: Vehicle | None = None
    truth_csv: Path | None = None
    manifest: Path | None = field(default=None, compare=False)

    @property
    def manifest_path(self) -> Path:
        """The manifest file errors about the session name (``root/session.toml`` if not read from a file)."""
        return self.manifest if self.manifest is not None else self.root / MANIFEST_NAME

    def recording(self, name: str) -> Recording:
        for rec in self.recordings:
            if rec.name == name:
                return rec
        raise ConfigError(f"{self.manifest_path}: no recording named '{name}'")

    def segments_of(self, recording: str) -> tuple[Segment, ...]:
        return tuple(s for s in self.segments if s.recording == recording)

    def validation_of(self, recording: str) -> tuple[Segment, ...]:
        return tuple(s for s in self.validation if s.recording == recording)


def is_session_dir(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a folder holding a ``session.toml``."""
    return _is(Path(path) / MANIFEST_NAME, "file")


def load_session(path: str | os.PathLike[str]) -> Session:
    """Parse ``path/session.toml`` (or a manifest file given directly) and check it.

    Raises :class:`ConfigError` naming the key at fault: unknown platform, a segment of an
    unknown recording, an empty or reversed time range, overlapping segments, a validation range
    outside every segment, a bag or CSV that does not exist.
    """
    p = Path(path)
    manifest = p if _is(p, "file") else p / MANIFEST_NAME
    if not _is(manifest, "file"):
        raise ConfigError(f"{p}: not a session directory (no {MANIFEST_NAME})")
    root = manifest.parent.resolve()
    raw = Section(load_toml(manifest), str(manifest))
    fmt = raw.str("format", FORMAT)
    if fmt != FORMAT:
        raise ConfigError(f"{manifest}: 'format' must be '{FORMAT}', got '{fmt}'")
    version = raw.int("version", VERSION)
    if version != VERSION:
        raise ConfigError(f"{manifest}: unsupported session manifest version {version} (this tool reads {VERSION})")
    name = raw.str("name", root.name)
    sensor = raw.str("sensor", "unknown")
    frame_rate = raw.float("frame_rate_hz", DEFAULT_FRAME_RATE_HZ, positive=True)

    t = raw.sub("topics", required=True)
    topics = Topics(cloud=t.str("cloud"), noise=t.str("noise", None), odometry=t.str("odometry", None),
                    disdrometer=t.str("disdrometer", None))
    t.reject_unknown()

    d = raw.sub("disdrometer")
    csv_name = d.str("csv", None)
    csv_path = _path_in(root, csv_name, f"{manifest} [disdrometer]", "csv") if csv_name else None
    if csv_path is not None and not _is(csv_path, "file"):
        raise ConfigError(f"{manifest} [disdrometer]: csv file '{csv_name}' not found in {root}")
    disdro = DisdrometerSource(csv=csv_path, time_column=d.str("time_column", "time"),
                               rate_column=d.str("rate_column", "rain_rate_mmh"),
                               stamp=d.str("stamp", DEFAULT_STAMP, choices=STAMPS),
                               interval_s=d.float("interval_s", None, positive=True))
    d.reject_unknown()
    tr = raw.sub("truth")
    truth_csv = None
    if tr.table:
        truth_name = tr.str("csv")
        truth_csv = _path_in(root, truth_name, f"{manifest} [truth]", "csv")
        if not _is(truth_csv, "file"):
            raise ConfigError(f"{manifest} [truth]: csv file '{truth_name}' not found in {root}")
        tr.reject_unknown()
    if disdro.csv is None and topics.disdrometer is None:
        raise ConfigError(f"{manifest}: no ground truth: give [disdrometer].csv or [topics].disdrometer")

    map_name = raw.str("map", None)
    map_file = _path_in(root, map_name, str(manifest), "map") if map_name else None
    if map_file is not None and not _is(map_file, "file"):
        raise ConfigError(f"{manifest}: map file '{map_name}' not found in {root}")

    recordings = []
    for sec in raw.subs("recordings", required=True):
        bag = _path_in(root, sec.str("bag"), sec.where, "bag")
        if not _is(bag, "any"):
            raise ConfigError(f"{sec.where}: bag '{sec.table['bag']}' not found in {root}")
        recordings.append(Recording(name=sec.str("name"), bag=bag,
                                    platform=sec.str("platform", "stationary", choices=PLATFORMS)))
        sec.reject_unknown()
    if not recordings:
        raise ConfigError(f"{manifest}: no [[recordings]]")
    names = [r.name for r in recordings]
    if len(set(names)) != len(names):
        raise ConfigError(f"{manifest}: duplicate recording names {names}")

    segments = tuple(_segment(s, names) for s in raw.subs("segments", required=True))
    if not segments:
        raise ConfigError(f"{manifest}: no [[segments]]")
    validation = tuple(_segment(s, names) for s in raw.subs("validation"))
    _check_no_overlap(segments, manifest)
    for v in validation:
        if not any(s.recording == v.recording and s.start_s <= v.start_s and v.end_s <= s.end_s for s in segments):
            raise ConfigError(f"{manifest}: validation range {v.start_s}..{v.end_s} of '{v.recording}' "
                              "lies outside every segment")
    vehicle = None
    vsec = raw.sub("vehicle")
    if vsec.table:
        lo, hi = vsec.floats("box_min_m"), vsec.floats("box_max_m")
        if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi)):
            raise ConfigError(f"{vsec.where}: box_min_m and box_max_m must be [x, y, z] (m, sensor frame) "
                              f"with each minimum below its maximum, got {list(lo)} and {list(hi)}")
        vehicle = Vehicle(box_min_m=(lo[0], lo[1], lo[2]), box_max_m=(hi[0], hi[1], hi[2]))
        vsec.reject_unknown()
    features = raw.table.get("features", {})
    raw._seen.add("features")
    if not isinstance(features, dict):
        raise ConfigError(f"{manifest}: [features] must be a table")
    raw.reject_unknown()
    return Session(root=root, name=name, sensor=sensor, frame_rate_hz=frame_rate, topics=topics,
                   disdrometer=disdro, recordings=tuple(recordings), segments=segments,
                   validation=validation, feature_defaults=dict(features), map_file=map_file, vehicle=vehicle,
                   truth_csv=truth_csv, manifest=manifest.resolve())


def _path_in(root: Path, name: str, where: str, key: str) -> Path:
    """``root / name``, or a ConfigError when ``name`` cannot be a path at all (NUL byte)."""
    if "\0" in name:
        raise ConfigError(f"{where}: '{key}' holds a NUL character: not a file name")
    return root / name


def _is(path: Path, kind: str) -> bool:
    """Whether ``path`` is a file (``kind="file"``) or exists; a name the OS refuses (too long,
    a loop of links, no permission) counts as absent instead of raising."""
    try:
        return path.is_file() if kind == "file" else path.exists()
    except (OSError, ValueError):
        return False


def _segment(sec: Section, recordings: list[str]) -> Segment:
    rec = sec.str("recording")
    if rec not in recordings:
        raise ConfigError(f"{sec.where}: unknown recording '{rec}' (known: {', '.join(recordings)})")
    start, end = sec.float("start_s"), sec.float("end_s")
    if not end > start:
        raise ConfigError(f"{sec.where}: end_s ({end}) must be after start_s ({start})")
    seg = Segment(recording=rec, start_s=start, end_s=end, name=sec.str("name", ""),
                  nominal_rate_mmh=sec.float("nominal_rate_mmh", None))
    sec.reject_unknown()
    return seg


def _check_no_overlap(segments: tuple[Segment, ...], manifest: Path) -> None:
    by_rec: dict[str, list[Segment]] = {}
    for s in segments:
        by_rec.setdefault(s.recording, []).append(s)
    for rec, segs in by_rec.items():
        segs.sort(key=lambda s: s.start_s)
        for a, b in zip(segs, segs[1:]):
            if b.start_s < a.end_s:
                raise ConfigError(f"{manifest}: segments '{a.name or a.start_s}' and '{b.name or b.start_s}' "
                                  f"of recording '{rec}' overlap")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite value {v} to TOML")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def manifest_text(session: Session) -> str:
    """The TOML text of ``session`` with paths relative to ``session.root``."""
    root = session.root

    def rel(p: Path) -> str:
        return os.path.relpath(p, root).replace(os.sep, "/")

    lines = [f'format = "{FORMAT}"', f"version = {VERSION}", f"name = {_toml_value(session.name)}",
             f"sensor = {_toml_value(session.sensor)}", f"frame_rate_hz = {_toml_value(float(session.frame_rate_hz))}"]
    if session.map_file is not None:
        lines.append(f"map = {_toml_value(rel(session.map_file))}")
    lines += ["", "[topics]"]
    for key in ("cloud", "noise", "odometry", "disdrometer"):
        value = getattr(session.topics, key)
        if value is not None:
            lines.append(f"{key} = {_toml_value(value)}")
    lines += ["", "[disdrometer]"]
    if session.disdrometer.csv is not None:
        lines.append(f"csv = {_toml_value(rel(session.disdrometer.csv))}")
    lines.append(f"time_column = {_toml_value(session.disdrometer.time_column)}")
    lines.append(f"rate_column = {_toml_value(session.disdrometer.rate_column)}")
    lines.append(f"stamp = {_toml_value(session.disdrometer.stamp)}")
    if session.disdrometer.interval_s is not None:
        lines.append(f"interval_s = {_toml_value(float(session.disdrometer.interval_s))}")
    if session.truth_csv is not None:
        lines += ["", "[truth]", f"csv = {_toml_value(rel(session.truth_csv))}"]
    if session.vehicle is not None:
        lines += ["", "[vehicle]", f"box_min_m = {_toml_value([float(x) for x in session.vehicle.box_min_m])}",
                  f"box_max_m = {_toml_value([float(x) for x in session.vehicle.box_max_m])}"]
    if session.feature_defaults:
        lines += ["", "[features]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in session.feature_defaults.items()]
    for rec in session.recordings:
        lines += ["", "[[recordings]]", f"name = {_toml_value(rec.name)}", f"bag = {_toml_value(rel(rec.bag))}",
                  f"platform = {_toml_value(rec.platform)}"]
    for table, segs in (("segments", session.segments), ("validation", session.validation)):
        for s in segs:
            lines += ["", f"[[{table}]]", f"recording = {_toml_value(s.recording)}"]
            if s.name:
                lines.append(f"name = {_toml_value(s.name)}")
            lines += [f"start_s = {_toml_value(float(s.start_s))}", f"end_s = {_toml_value(float(s.end_s))}"]
            if s.nominal_rate_mmh is not None:
                lines.append(f"nominal_rate_mmh = {_toml_value(float(s.nominal_rate_mmh))}")
    return "\n".join(lines) + "\n"


def write_session_manifest(session: Session) -> Path:
    """Write ``session.root/session.toml`` atomically and return its path."""
    path = session.root / MANIFEST_NAME
    atomic_write_text(path, manifest_text(session))
    return path
