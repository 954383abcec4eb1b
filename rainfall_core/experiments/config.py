"""Experiment configs: TOML -> frozen dataclasses, validated before any long work starts.

An experiment names a session (an existing session directory, or a simulator preset plus a
seed), static model and dataset parameters, and one or more sweeps, each varying one parameter
(the rows of the paper's Table I). Example::

    name = "primary"
    title = "Primary experiment set"

    [session]
    preset = "sim_primary.toml"   # simulator preset (relative to this file, then sample_configs/)
    seed = 1
    # dir = "/data/facility-2026"  # ... or an existing session directory (not both)
    # cache_dir = "/tmp/sessions"  # where simulated sessions are kept (default: <user cache>/sessions)

    [model]                        # static model parameters (a sweep may vary one of them)
    depth = 2
    threshold_preset = "primary"   # model.default_thresholds(depth, preset) ...
    [model.thresholds]             # ... unless given explicitly per depth (level order)
    depth_3 = [112.7, 47.0, 197.0, 21.2, 77.5, 152.5, 246.2]

    [features]                     # static dataset parameters: duration_s, crop_size_m, step_s,
    platforms = ["stationary", "moving"]   # noise (unset: the defaults of rainfall_core.settings)

    [evaluation]
    cutoffs = [0.25, 0.10]
    calibration_bins = 10

    [report]
    paper_reference = "table1"     # compare with Table I, the secondary set (Fig. 7), or "none"
    # which run the uncertainty-filter figure (Fig. 6, row 3) shows:
    baseline_sweep = "duration"
    baseline_value = 15.0

    [[sweeps]]
    name = "crop"
    title = "Crop box experiments"
    parameter = "crop_size_m"
    values = [10.0, 15.0, 20.0]
    platforms = ["stationary"]     # a sweep may override any static parameter

Everything that can be checked without simulating or reading the whole session is checked by
:func:`load_experiment_config`: unknown keys and parameters, missing sessions and presets, depths
without thresholds, crop boxes larger than the scene, durations longer than a usable segment or a
validation range, platforms the session does not have. Each message names the file and the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from rainfall_core import settings as S
from rainfall_core.config import Section, load_toml
from rainfall_core.errors import ConfigError, RainfallError
from rainfall_core.evaluation import CALIBRATION_BINS
from rainfall_core.io.session import PLATFORMS, is_session_dir, load_session
from rainfall_core.model.settings import ModelConfig, parse_model_section
from rainfall_core.preprocess.ground_truth import TRIM
from rainfall_core.settings import DatasetSettings

# Sample configs ship next to the package; presets named in a config are looked up there too.
SAMPLE_CONFIGS = Path(__file__).resolve().parents[2] / "sample_configs"

MODEL_PARAMETERS = ("depth", "degree", "max_iter", "tol", "seed")  # keys of ModelConfig a sweep may set
DATASET_PARAMETERS = ("duration_s", "crop_size_m", "step_s", "noise", "platforms")
SWEEPABLE = ("depth", "degree", "duration_s", "crop_size_m", "step_s", "noise")
PAPER_REFERENCES = ("table1", "secondary", "none")
#: The bounds of every swept value: the settings' one home.
_PARAMS = {p.key: p for p in (S.DEPTH, S.DEGREE, S.MAX_ITER, S.TOL, S.MODEL_SEED, S.DURATION_S, S.CROP_SIZE_M,
                              S.STEP_S, S.NOISE)}

# The ground-truth filter drops TRIM disdrometer readings at each end of a segment (10: 100 s at
# the Parsivel's 0.1 Hz).
TRIM_READINGS = TRIM  # the ground-truth filter's own constant (one home)
DEFAULT_INTERVAL_S = 10.0


@dataclass(frozen=True)
class SessionSpec:
    """Where the data comes from: ``dir`` (an existing session) or ``preset`` + ``seed``.

    ``cache_dir`` holds simulated sessions so that a second run re-uses them.
    """

    dir: Path | None
    preset: Path | None
    seed: int | None
    cache_dir: Path

    @property
    def simulated(self) -> bool:
        return self.preset is not None

    def cache_key(self) -> str:
        """Folder name of the simulated session (:func:`rainfall_core.simulation.cache.session_key`)."""
        from rainfall_core.simulation.cache import session_key

        assert self.preset is not None
        return session_key(self.preset, self.seed)


@dataclass(frozen=True)
class RunSpec:
    """One configuration: a value of a sweep's parameter with every other parameter static."""

    sweep: str
    parameter: str
    value: Any
    label: str
    model: ModelConfig
    dataset: DatasetSettings

    @property
    def run_id(self) -> str:
        """A file-name safe id, e.g. ``depth-2``, ``duration-15s`` or ``crop-20m``."""
        txt = f"{self.value:g}" if isinstance(self.value, float) else str(self.value)
        unit = "s" if self.parameter.endswith("_s") else "m" if self.parameter.endswith("_m") else ""
        return _slug(f"{self.sweep}-{txt}{unit}")

    def model_key(self) -> tuple:
        """Runs with equal keys give identical results (training is seeded): train once."""
        return (self.dataset.features_key(), self.model.key())


@dataclass(frozen=True)
class SweepSpec:
    name: str
    title: str
    parameter: str
    values: tuple[Any, ...]
    runs: tuple[RunSpec, ...]

    def static_description(self) -> str:
        """The sweep's static parameters in the words of Table I's header rows."""
        run = self.runs[0]
        parts = []
        plat = run.dataset.platforms
        parts.append("All data" if set(plat) == set(PLATFORMS) else
                     f"{' and '.join(p.capitalize() for p in plat)} data only")
        if self.parameter != "depth":
            parts.append(f"tree depth: {run.model.depth}")
        if self.parameter != "duration_s":
            parts.append(f"sampling duration: {_num(run.dataset.duration_s)} s")
        if self.parameter != "crop_size_m":
            parts.append(f"crop box: {_num(run.dataset.crop_size_m)} m")
        return ", ".join(parts)


@dataclass(frozen=True)
class SessionLimits:
    """What the session (or the preset that will make it) allows; used to check sweep values.

    Attributes:
        platforms: platform of each recording, by recording name.
        usable_segment_s: usable length (after ground-truth trimming) of each segment, by
            recording name.
        validation_s: length of each validation range, by recording name.
        scene_extent_m: side of the largest square around the sensor that lies inside the
            scene (None if unknown).
        frame_rate_hz: lidar frame rate.
        source: how the limits were found (for messages).
        trim_s: ground truth trimmed at each end of a segment.
    """

    platforms: dict[str, str]
    usable_segment_s: dict[str, tuple[float, ...]]
    validation_s: dict[str, tuple[float, ...]]
    scene_extent_m: float | None
    frame_rate_hz: float
    source: str
    trim_s: float = TRIM_READINGS * DEFAULT_INTERVAL_S


@dataclass(frozen=True)
class ExperimentConfig:
    """A parsed and validated experiment config."""

    path: Path
    name: str
    title: str
    session: SessionSpec
    sweeps: tuple[SweepSpec, ...]
    cutoffs: tuple[float, ...]
    calibration_bins: int
    baseline_sweep: str | None
    baseline_value: Any
    paper_reference: str
    timing_points: tuple[int, ...]
    timing_repeats: int
    limits: SessionLimits | None = field(default=None, compare=False)

    @property
    def runs(self) -> tuple[RunSpec, ...]:
        return tuple(r for s in self.sweeps for r in s.runs)

    def sweep(self, name: str) -> SweepSpec:
        for s in self.sweeps:
            if s.name == name:
                return s
        raise KeyError(name)


def load_experiment_config(path: str | os.PathLike[str], *, cache_dir: str | os.PathLike[str] | None = None,
                           check_session: bool = True) -> ExperimentConfig:
    """Parse and validate an experiment config.

    Args:
        path: the TOML file.
        cache_dir: overrides ``[session].cache_dir`` (where simulated sessions are kept).
        check_session: also inspect the session (or preset) and check every sweep value against
            it. Only tests of the pure parsing switch this off.
    Raises:
        ConfigError naming the file and the key at fault.
    """
    path = Path(path)
    raw = Section(load_toml(path), str(path))
    name = raw.str("name", path.stem)
    title = raw.str("title", name)
    session = _session_spec(raw.sub("session", required=True), path, cache_dir)

    static_model = parse_model_section(raw.sub("model"))  # the model configs' parser and dialect

    feat = raw.sub("features")
    static_data = {
        "duration_s": S.DURATION_S.read(feat),
        "crop_size_m": S.CROP_SIZE_M.read(feat),
        "step_s": S.STEP_S.read(feat),
        "noise": S.NOISE.read(feat) if feat.has("noise") else None,
        "platforms": _platforms(feat, "platforms", PLATFORMS),
    }
    feat.reject_unknown()

    ev = raw.sub("evaluation")
    cutoffs = S.check_cutoffs(ev.floats("cutoffs", S.DEFAULT_CUTOFFS), f"{ev.where} cutoffs")
    bins = ev.int("calibration_bins", CALIBRATION_BINS, minimum=2, maximum=100)
    ev.reject_unknown()

    timing = raw.sub("timing")
    timing_points = tuple(int(v) for v in timing.floats("frame_points", (524, 2093), positive=True))
    timing_repeats = timing.int("repeats", 5, minimum=1, maximum=1000)
    timing.reject_unknown()

    sweeps = []
    for sec in raw.subs("sweeps", required=True):
        sweeps.append(_sweep(sec, static_model, static_data))
    if not sweeps:
        raise ConfigError(f"{path}: no [[sweeps]]")
    names = [s.name for s in sweeps]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: duplicate sweep names {names}")

    rep = raw.sub("report")
    paper_reference = rep.str("paper_reference", "table1", choices=PAPER_REFERENCES)
    baseline_sweep = rep.str("baseline_sweep", None)
    baseline_value = rep.table.get("baseline_value")
    rep._seen.add("baseline_value")
    rep.reject_unknown()
    if baseline_sweep is not None:
        if baseline_sweep not in names:
            raise ConfigError(f"{rep.where}: 'baseline_sweep' names unknown sweep '{baseline_sweep}' "
                              f"(sweeps: {', '.join(names)})")
        sweep = sweeps[names.index(baseline_sweep)]
        if baseline_value is None or not any(_same(baseline_value, v) for v in sweep.values):
            raise ConfigError(f"{rep.where}: 'baseline_value' must be one of the values of sweep "
                              f"'{baseline_sweep}' ({', '.join(str(v) for v in sweep.values)}), got {baseline_value!r}")
    elif baseline_value is not None:
        raise ConfigError(f"{rep.where}: 'baseline_value' needs 'baseline_sweep'")
    raw.reject_unknown()

    cfg = ExperimentConfig(path=path, name=name, title=title, session=session, sweeps=tuple(sweeps),
                           cutoffs=cutoffs, calibration_bins=bins, baseline_sweep=baseline_sweep,
                           baseline_value=baseline_value, paper_reference=paper_reference,
                           timing_points=timing_points,
                           timing_repeats=timing_repeats)
    if check_session:
        limits = session_limits(session)
        check_runs(cfg, limits)
        cfg = replace(cfg, limits=limits)
    return cfg


# ----------------------------------------------------------------------------------- parsing

def _session_spec(sec: Section, path: Path, cache_override: str | os.PathLike[str] | None) -> SessionSpec:
    dir_value = sec.str("dir", None)
    preset_value = sec.str("preset", None)
    seed = sec.int("seed", None, minimum=0)
    cache_value = sec.str("cache_dir", None)
    sec.reject_unknown()
    if (dir_value is None) == (preset_value is None):
        raise ConfigError(f"{sec.where}: give exactly one of 'dir' (an existing session directory) "
                          "or 'preset' (a simulator preset, with 'seed')")
    base = path.resolve().parent
    if cache_override is not None:
        cache_dir = Path(cache_override)
    elif cache_value is not None:
        cache_dir = _relative(cache_value, base)
    else:
        from rainfall_core.simulation.cache import sessions_dir

        cache_dir = sessions_dir()  # beside the frame-table cache (LIDAR_RAINFALL_CACHE)
    if dir_value is not None:
        if seed is not None:
            raise ConfigError(f"{sec.where}: 'seed' only applies to a simulator 'preset', not to 'dir'")
        d = _relative(dir_value, base)
        if not d.exists():
            raise ConfigError(f"{sec.where}: session directory '{dir_value}' not found (looked at {d})")
        if not is_session_dir(d):
            raise ConfigError(f"{sec.where}: '{dir_value}' is not a session directory (no session.toml in {d})")
        return SessionSpec(dir=d, preset=None, seed=None, cache_dir=cache_dir)
    if seed is None:
        raise ConfigError(f"{sec.where}: a simulator 'preset' needs a 'seed' (an integer)")
    candidates = list(dict.fromkeys([_relative(preset_value, base), SAMPLE_CONFIGS / preset_value]))
    for cand in candidates:
        if cand.is_file():
            return SessionSpec(dir=None, preset=cand.resolve(), seed=seed, cache_dir=cache_dir)
    raise ConfigError(f"{sec.where}: simulator preset '{preset_value}' not found "
                      f"(looked at {', '.join(str(c) for c in candidates)})")


def _relative(value: str, base: Path) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def _platforms(sec: Section, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
    values = sec.strs(key, default)
    if not values:
        raise ConfigError(f"{sec.where}: '{key}' must name at least one platform ({', '.join(PLATFORMS)})")
    for v in values:
        if v not in PLATFORMS:
            raise ConfigError(f"{sec.where}: '{key}' must hold platforms {', '.join(PLATFORMS)}; got '{v}'")
    return tuple(sorted(set(values), key=PLATFORMS.index))


def _sweep(sec: Section, static_model: ModelConfig, static_data: dict) -> SweepSpec:
    name = sec.str("name")
    if not name or not all(c.isalnum() or c in "-_" for c in name):
        raise ConfigError(f"{sec.where}: 'name' must be letters, digits, '-' or '_', got '{name}'")
    title = sec.str("title", name)
    parameter = sec.str("parameter")
    if parameter not in SWEEPABLE:
        known = ", ".join(SWEEPABLE)
        raise ConfigError(f"{sec.where}: unknown parameter '{parameter}' (known: {known})")
    raw_values = sec._get("values", None)
    if not isinstance(raw_values, list) or not raw_values:
        raise ConfigError(f"{sec.where}: 'values' must be a non-empty array")
    values = tuple(_sweep_value(sec.where, parameter, v, i) for i, v in enumerate(raw_values))
    if len(set(values)) != len(values):
        raise ConfigError(f"{sec.where}: 'values' holds duplicates {list(values)}")

    model: dict[str, Any] = {}
    data = dict(static_data)
    for key in MODEL_PARAMETERS + DATASET_PARAMETERS:
        if not sec.has(key):
            continue
        if key == parameter:
            raise ConfigError(f"{sec.where}: '{key}' is the swept parameter; give it in 'values' only")
        target = model if key in MODEL_PARAMETERS else data
        if key == "platforms":
            target[key] = _platforms(sec, key, PLATFORMS)
        else:
            target[key] = _sweep_value(sec.where, key, sec._get(key, None), None)
    sec.reject_unknown()

    runs = []
    for v in values:
        m = dict(model)
        d = dict(data)
        (m if parameter in MODEL_PARAMETERS else d)[parameter] = v
        run_model = replace(static_model, **m)
        try:  # every run's depth has thresholds, checked now (not after the session was simulated)
            run_model.thresholds_for(run_model.depth)
        except ConfigError as exc:
            raise ConfigError(f"{sec.where}: {parameter} = {v}: {exc}") from None
        runs.append(RunSpec(sweep=name, parameter=parameter, value=v, label=value_label(parameter, v),
                            model=run_model, dataset=DatasetSettings(**d)))
    return SweepSpec(name=name, title=title, parameter=parameter, values=values, runs=tuple(runs))


def _sweep_value(where: str, parameter: str, value: Any, index: int | None) -> Any:
    """A swept (or per-sweep static) value, checked against the setting's one rule."""
    key = parameter if index is None else f"values[{index}]"
    param = _PARAMS[parameter]
    if not param.ok(value) or (param.integer and not isinstance(value, int)):
        raise ConfigError(f"{where}: '{key}' of {parameter} must be {'an integer ' if param.integer else ''}"
                          f"{param.rule()}, got {value!r}")
    return param.check(value)


def value_label(parameter: str, value: Any) -> str:
    """The column heading of a value, as in Table I."""
    if parameter == "depth":
        return "Depth 0 (single expert)" if value == 0 else f"Depth {value}"
    if parameter == "duration_s":
        return f"{_num(value)} s"
    if parameter == "crop_size_m":
        return f"{_num(value)} m"
    if parameter == "step_s":
        return f"step {_num(value)} s"
    return f"{parameter} {value}"


def _num(v: float) -> str:
    return f"{v:g}"


def _slug(text: str) -> str:
    out = "".join(c if c.isalnum() else "-" for c in text.lower().split("(")[0].strip())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return math.isclose(float(a), float(b))
    return a == b


# --------------------------------------------------------------------------- session checks

def session_limits(spec: SessionSpec) -> SessionLimits:
    """Inspect the session directory, or the preset that will make it, without long work."""
    if spec.preset is not None:
        # The preset defines the session completely (and its scene, which a manifest does not).
        return limits_from_preset(spec.preset)
    assert spec.dir is not None  # a SessionSpec has exactly one of them
    return limits_from_session(load_session(spec.dir))


def limits_from_session(session) -> SessionLimits:
    """Limits of a loaded :class:`~rainfall_core.io.session.Session`.

    The scene size of a recorded session is what its manifest declares as ``scene_extent_m`` in
    ``[features]`` (the side of the largest square around the sensor inside the scene); without
    it the crop box is not checked. (Reading it off a cloud is unreliable: raw clouds are often
    stored cropped or thinned, and a check that rejects a valid config is worse than none.) The
    ground-truth trim is 10 readings at the disdrometer's interval (median spacing of the CSV
    log; 10 s if there is none).
    """
    trim_s = TRIM_READINGS * _disdrometer_interval_s(session)
    platforms = {r.name: r.platform for r in session.recordings}
    usable = {r.name: tuple(max(0.0, s.duration_s - 2 * trim_s) for s in session.segments_of(r.name))
              for r in session.recordings}
    validation = {r.name: tuple(v.duration_s for v in session.validation_of(r.name)) for r in session.recordings}
    extent = _scene_extent_from_manifest(session)
    return SessionLimits(platforms=platforms, usable_segment_s=usable, validation_s=validation,
                         scene_extent_m=extent, frame_rate_hz=session.frame_rate_hz,
                         source=str(session.root), trim_s=trim_s)


def _disdrometer_interval_s(session) -> float:
    """Median spacing of the disdrometer log (s), DEFAULT_INTERVAL_S if it cannot be read cheaply."""
    csv = session.disdrometer.csv
    if csv is None:
        return DEFAULT_INTERVAL_S
    try:
        from rainfall_core.io.disdrometer import read_disdrometer_csv

        t, _ = read_disdrometer_csv(csv, session.disdrometer.time_column, session.disdrometer.rate_column)
    except ImportError:
        return DEFAULT_INTERVAL_S
    except RainfallError as exc:
        raise ConfigError(f"{session.root}: cannot read the disdrometer log: {exc}") from None
    import numpy as np

    dt = np.diff(np.sort(np.asarray(t, dtype=float)))
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else DEFAULT_INTERVAL_S


def _scene_extent_from_manifest(session) -> float | None:
    value = session.feature_defaults.get("scene_extent_m")
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
        raise ConfigError(f"{session.root}/session.toml [features]: 'scene_extent_m' must be a positive number, "
                          f"got {value!r}")
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def limits_from_preset(preset_path: Path) -> SessionLimits:
    """Limits of the session a simulator preset will make (the preset is validated too)."""
    from rainfall_core.simulation import load_preset

    preset = load_preset(preset_path)
    return _limits_of_preset(preset, str(preset_path), TRIM_READINGS * float(preset.disdrometer.interval_s))


def _limits_of_preset(preset, source: str, trim_s: float) -> SessionLimits:
    """Limits of the session ``preset`` will make: its recordings, segments and scene."""
    from rainfall_core.simulation.scene import Box, make_scene

    platforms = {r.name: r.platform for r in preset.recordings}
    usable = {r.name: tuple(max(0.0, s.duration_s - 2 * trim_s) for s in r.segments) for r in preset.recordings}
    validation = {r.name: tuple(min(preset.validation_s, s.duration_s) for s in r.segments) if preset.validation_s > 0
                  else () for r in preset.recordings}
    # The scene is bounded by an enclosing hollow box (the rain hall); an open road is unbounded.
    scene = make_scene(preset.scene)
    spans = [min(b.hi[0] - b.lo[0], b.hi[1] - b.lo[1]) for b in scene.world if isinstance(b, Box) and b.hollow]
    return SessionLimits(platforms=platforms, usable_segment_s=usable, validation_s=validation,
                         scene_extent_m=min(spans) if spans else None,
                         frame_rate_hz=float(preset.sensor.frame_rate_hz), source=f"preset {source}",
                         trim_s=trim_s)


def check_runs(cfg: ExperimentConfig, limits: SessionLimits) -> None:
    """Check that every run can be built from the session; raise ConfigError naming the sweep."""
    for sweep in cfg.sweeps:
        where = f"{cfg.path} [[sweeps]] '{sweep.name}'"
        for run in sweep.runs:
            d = run.dataset
            recs = [r for r, p in limits.platforms.items() if p in d.platforms]
            if not recs:
                have = ", ".join(sorted(set(limits.platforms.values()))) or "none"
                raise ConfigError(f"{where}: no {' or '.join(d.platforms)} recordings in the session "
                                  f"{limits.source} (it has: {have})")
            if limits.scene_extent_m is not None and d.crop_size_m > limits.scene_extent_m:
                raise ConfigError(f"{where}: crop box of {d.crop_size_m:g} m is larger than the scene "
                                  f"({limits.scene_extent_m:.1f} m across, {limits.source})")
            S.window_frames(d.duration_s, limits.frame_rate_hz, where)
            S.step_frames(d.step_s, limits.frame_rate_hz, where)
            longest = max((u for r in recs for u in limits.usable_segment_s[r]), default=0.0)
            if d.duration_s > longest:
                raise ConfigError(f"{where}: duration_s = {d.duration_s:g} s is longer than every usable "
                                  f"segment (longest {longest:g} s after trimming {limits.trim_s:g} s "
                                  f"at each end, {limits.source})")
            val = [v for r in recs for v in limits.validation_s[r]]
            if val and d.duration_s > max(val):
                raise ConfigError(f"{where}: duration_s = {d.duration_s:g} s is longer than every "
                                  f"validation range (longest {max(val):g} s, {limits.source}): "
                                  "no validation windows could be built")
