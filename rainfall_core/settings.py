"""The one home of every user-facing setting: its default, bounds, allowed values and TOML reading.

Every entry point reads these: the TOML parsers (:class:`rainfall_core.dataset.DatasetConfig`,
:func:`rainfall_core.model.settings.parse_model_section`, the experiment configs), the CLI
(argparse defaults and choices), the API (pydantic bounds through :mod:`app.server.params`,
the page through ``/api/config`` = :func:`describe`) and the viewer's sliders. A rule written
anywhere else is a bug.

This module is a leaf (it imports only :mod:`rainfall_core.config` and
:mod:`rainfall_core.errors`) so that the types it describes (crop box, noise settings, model
settings) can import it.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Generic, TypeVar, cast

from rainfall_core.config import Section
from rainfall_core.errors import ConfigError

__all__ = [
    "Param", "VectorParam", "Constraints", "check_params", "CROP_SIZE_M", "Z_MIN_M", "Z_MAX_M", "DURATION_S", "STEP_S",
    "NOISE", "NOISE_MODES", "RAIN_LABELS", "LABEL_FIELD", "VOXEL_M", "STATIC_FRACTION", "MAP_DISTANCE_M",
    "FRAME_FEATURES", "FRAME_FEATURE_NAMES", "DEPTH", "DEGREE", "MAX_ITER", "TOL", "MODEL_SEED", "PRIOR",
    "SUPPORT_MMH", "WINDOW_REL", "WINDOW_FLOOR_MMH", "CUTOFF", "DEFAULT_CUTOFFS", "MAX_THRESHOLDS", "PLATFORMS",
    "DISDROMETER_STAMPS", "DEFAULT_DISDROMETER_STAMP", "DEFAULT_FRAME_RATE_HZ",
    "DatasetSettings", "DATASET_PARAMS", "MODEL_PARAMS", "describe",
    "check_cutoffs", "INTENSITY_MIN", "INTENSITY_MAX", "EXCLUDE_BOX_M", "MAX_EXCLUDE_BOXES", "check_exclude_boxes",
    "check_intensity_range", "MAX_VOXELS", "MIN_WINDOW_FRAMES", "MIN_STEP_FRAMES", "window_frames", "step_frames",
    "check_voxel_grid", "GATE_KEYS",
]


@dataclass(frozen=True)
class Param:
    """One scalar setting.

    Attributes:
        key: its name everywhere (TOML key, CLI flag without ``--``, API field / query name).
        default: the value when nobody says otherwise (None: no default, e.g. "the session's").
        minimum, maximum: bounds (None: unbounded); ``*_open``: the bound itself is excluded.
        choices: the allowed values of a text setting.
        unit: for help texts ("m", "s", "mm/h", "").
        help: one line for help texts and the page.
    """

    key: str
    default: Any
    minimum: float | None = None
    maximum: float | None = None
    minimum_open: bool = False
    maximum_open: bool = False
    choices: tuple[str, ...] | None = None
    integer: bool = False
    unit: str = ""
    help: str = ""

    # ---- the rule -------------------------------------------------------------------------

    def rule(self) -> str:
        """The bounds as text, e.g. ``"> 0 and <= 100"`` or ``"one of none, label"``."""
        if self.choices is not None:
            return f"one of {', '.join(self.choices)}"
        parts = []
        if self.minimum is not None:
            parts.append(f"{'>' if self.minimum_open else '>='} {self.minimum:g}")
        if self.maximum is not None:
            parts.append(f"{'<' if self.maximum_open else '<='} {self.maximum:g}")
        return " and ".join(parts) or "any number"

    def ok(self, value: Any) -> bool:
        """Whether ``value`` obeys the rule (type included)."""
        if self.choices is not None:
            return isinstance(value, str) and value in self.choices
        if isinstance(value, bool) or not isinstance(value, numbers.Real):  # numpy scalars too
            return False
        if self.integer and not float(value).is_integer():
            return False
        v = float(value)
        if not math.isfinite(v):
            return False
        if self.minimum is not None and (v <= self.minimum if self.minimum_open else v < self.minimum):
            return False
        if self.maximum is not None and (v >= self.maximum if self.maximum_open else v > self.maximum):
            return False
        return True

    def check(self, value: Any, where: str = "") -> Any:
        """``value`` if it obeys the rule, else :class:`ConfigError` naming ``where``, the key and the rule."""
        if not self.ok(value):
            prefix = f"{where}: " if where else ""
            raise ConfigError(f"{prefix}'{self.key}' must be {self.rule()}, got {value!r}")
        if self.choices is not None:
            return value
        return int(value) if self.integer else float(value)

    def read(self, section: Section, default: Any = None) -> Any:
        """The value of :attr:`key` in a TOML table (``default``, else :attr:`default`, if absent)."""
        fallback = self.default if default is None else default
        value: Any
        if self.choices is not None:
            value = section.str(self.key, fallback)
        elif self.integer:
            value = section.int(self.key, fallback)
        else:
            value = section.float(self.key, fallback)
        return value if value is None else self.check(value, section.where)

    # ---- derived forms for the front ends -------------------------------------------------

    def as_dict(self) -> dict[str, Any]:
        """JSON form for ``/api/config`` (the page builds its inputs from it)."""
        return {"key": self.key, "default": self.default, "minimum": self.minimum, "maximum": self.maximum,
                "minimum_open": self.minimum_open, "maximum_open": self.maximum_open,
                "choices": list(self.choices) if self.choices is not None else None,
                "integer": self.integer, "unit": self.unit, "help": self.help}


#: The tuple type of a :class:`VectorParam`'s value, e.g. ``tuple[float, float]``.
V = TypeVar("V", bound=tuple)


@dataclass(frozen=True)
class VectorParam(Generic[V]):
    """One setting made of a fixed number of numbers (the VB prior, the mixture's support).

    Attributes:
        key: its name everywhere (TOML key, model-file field).
        default: the value when nobody says otherwise.
        names: what each number is, e.g. ``("lo", "hi")`` (their count is the length).
        minimum, minimum_open: the bound of every number (None: unbounded).
        increasing: the numbers must rise strictly (``lo < hi``).
        unit, help: for help texts and the page.
    """

    key: str
    default: V
    names: tuple[str, ...]
    minimum: float | None = None
    minimum_open: bool = False
    increasing: bool = False
    unit: str = ""
    help: str = ""

    def rule(self) -> str:
        """The rule as text, e.g. ``"2 numbers [lo, hi], each >= 0, rising"``."""
        text = f"{len(self.names)} numbers [{', '.join(self.names)}]"
        if self.minimum is not None:
            text += f", each {'>' if self.minimum_open else '>='} {self.minimum:g}"
        if self.increasing:
            text += f", {' < '.join(self.names)}"
        return text

    def ok(self, value: Any) -> bool:
        """Whether ``value`` obeys the rule (a sequence of :attr:`names` finite numbers)."""
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != len(self.names):
            return False
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) for v in value):
            return False
        v = [float(x) for x in value]
        if self.minimum is not None and any(x <= self.minimum if self.minimum_open else x < self.minimum for x in v):
            return False
        return not self.increasing or all(a < b for a, b in zip(v, v[1:]))

    def check(self, value: Any, where: str = "") -> V:
        """``value`` as a tuple of floats if it obeys the rule, else :class:`ConfigError` naming
        ``where``, the key and the rule."""
        seq = list(value) if isinstance(value, Sequence) and not isinstance(value, (str, bytes)) else value
        if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # a numpy array
            seq = value.tolist()
        if not self.ok(seq):
            prefix = f"{where}: " if where else ""
            raise ConfigError(f"{prefix}'{self.key}' must be {self.rule()}, got {value!r}")
        return cast(V, tuple(float(v) for v in seq))

    def read(self, section: Section) -> V:
        """The value of :attr:`key` in a TOML table (:attr:`default` if absent)."""
        return self.check(section.floats(self.key, self.default), section.where)


#: The rule of each keyword of a constructor, as data (scikit-learn's ``_parameter_constraints``).
Constraints = Mapping[str, Param | VectorParam[Any]]


def check_params(constraints: Constraints, values: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """Every value of ``values`` checked by its rule in ``constraints``: the checked values (ints,
    floats, tuples of floats), or :class:`ConfigError` naming ``where`` and the first bad key."""
    return {name: constraints[name].check(value, where) for name, value in values.items()}


# ---- dataset settings ([features] of a manifest or dataset config) --------------------------

CROP_SIZE_M = Param("crop_size_m", 10.0, 0.0, 100.0, minimum_open=True, unit="m",
                    help="x/y side of the square crop box centred on the sensor (paper: 10, 15, 20)")
#: The crop box's z range in the sensor frame (also z_min_m < z_max_m, checked by the crop box).
Z_MIN_M = Param("z_min_m", -1.0, unit="m", help="bottom of the crop box in the sensor frame")
Z_MAX_M = Param("z_max_m", 4.0, unit="m", help="top of the crop box in the sensor frame")
#: A window holds at least two frames (its std features are 0 over one); windows step by at least one.
MIN_WINDOW_FRAMES = 2
MIN_STEP_FRAMES = 1
DURATION_S = Param("duration_s", 10.0, 0.0, 120.0, minimum_open=True, unit="s",
                   help="sampling duration of a window (paper: 5, 10, 15); a whole number of frames")
STEP_S = Param("step_s", 1.0, 0.0, 120.0, minimum_open=True, unit="s",
               help="distance between window starts; a whole number of frames")
NOISE_MODES: tuple[str, ...] = ("none", "label", "background", "map")
NOISE = Param("noise", "none", choices=NOISE_MODES, help="rain-noise extraction mode")
#: ``noise = "label"``: classes that are rain, and the per-point field holding the class.
RAIN_LABELS: tuple[int, ...] = (1,)
LABEL_FIELD = "label"
#: noise = background: the voxel side is at least 1 cm (finer than any lidar's range precision,
#: ~2 cm) and the crop box holds at most MAX_VOXELS of them (an int32 count each: 200 MB).
VOXEL_M = Param("voxel_m", 0.1, 0.01, unit="m", help="noise = background: voxel side")
MAX_VOXELS = 50_000_000
STATIC_FRACTION = Param("static_fraction", 0.5, 0.0, 1.0, minimum_open=True, maximum_open=True,
                        help="noise = background: a voxel occupied in more frames than this is static")
MAP_DISTANCE_M = Param("map_distance_m", 0.2, 0.0, minimum_open=True, unit="m",
                       help="noise = map: points closer than this to the map are removed")
#: The point gate after the crop box (:mod:`rainfall_core.preprocess.exclusion`): exclusion boxes
#: [x_min, y_min, z_min, x_max, y_max, z_max] in the sensor frame (each corner coordinate obeys
#: EXCLUDE_BOX_M, each minimum below its maximum, at most MAX_EXCLUDE_BOXES boxes) and the kept
#: intensity range (closed, within the sensor's 0..255; intensity_min <= intensity_max). Unset
#: (None): the manifest's [features] choice.
EXCLUDE_BOX_M = Param("exclude_boxes", None, -100.0, 100.0, unit="m",
                      help="boxes whose points are removed: [x_min, y_min, z_min, x_max, y_max, z_max] each, sensor "
                           "frame")
MAX_EXCLUDE_BOXES = 16
#: The gate keys of a dataset (DatasetSettings fields, [features] keys, request fields).
GATE_KEYS: tuple[str, ...] = ("exclude_boxes", "intensity_min", "intensity_max")
INTENSITY_MIN = Param("intensity_min", None, 0.0, 255.0, help="lowest intensity kept (closed range)")
INTENSITY_MAX = Param("intensity_max", None, 0.0, 255.0, help="highest intensity kept (closed range)")

#: Default per-frame features (window features are mean/std of each).
FRAME_FEATURES: tuple[str, ...] = ("count", "intensity", "range", "mst")
#: Every per-frame feature a dataset may select, in the order of
#: :data:`rainfall_core.features.frame.FEATURES` (which computes them and checks it has exactly these).
FRAME_FEATURE_NAMES: tuple[str, ...] = ("count", "intensity", "range", "mst", "median_intensity", "std_intensity",
                                        "height", "mst_length", "mst_mean_edge")

#: Platforms a recording can be on (a session manifest's ``platform``).
PLATFORMS: tuple[str, ...] = ("stationary", "moving")
#: How a disdrometer log stamps each reading within its interval (manifest ``[disdrometer] stamp``,
#: simulator presets' ``[disdrometer] stamp``); readings are centred before filtering. Loggers
#: stamp the end of the interval (a Parsivel telegram reports the interval before it).
DISDROMETER_STAMPS = ("end", "start", "mid")
DEFAULT_DISDROMETER_STAMP = "end"
#: The frame rate of a recording whose manifest names none and of a live stream not told otherwise,
#: Hz: automotive spinning lidars default to 600 rpm (Velodyne VLP/VLS, Ouster OS1 in 1024x10 mode).
DEFAULT_FRAME_RATE_HZ = 10.0

# ---- model settings ([model] of a model or experiment config) -------------------------------

DEPTH = Param("depth", 2, 0, 6, integer=True, help="gate tree depth (2**depth experts)")
#: Most thresholds of one tree (depth :data:`DEPTH`.maximum).
MAX_THRESHOLDS = 2 ** int(DEPTH.maximum or 0) - 1
DEGREE = Param("degree", 2, 0, 4, integer=True, help="polynomial basis degree of every node")
MAX_ITER = Param("max_iter", 1000, 1, 10 ** 7, integer=True, help="most VB iterations per node")
TOL = Param("tol", 1e-6, 0.0, minimum_open=True, help="VB convergence tolerance (relative ELBO change)")
MODEL_SEED = Param("seed", 0, 0, 2 ** 63 - 1, integer=True, help="random seed of the fit")
PRIOR: VectorParam[tuple[float, float, float, float]] = VectorParam(
    "prior", (1.0, 1.0, 1.0, 1.0), ("a0", "b0", "c0", "d0"), 0.0, minimum_open=True,
    help="Gamma shape/rate of the weight precision (a0, b0) and of the noise precision (c0, d0)")
#: Its default is also the one fallback of a view without a model (:func:`rainfall_core.model.support_of`).
SUPPORT_MMH: VectorParam[tuple[float, float]] = VectorParam(
    "support_mmh", (0.0, 400.0), ("lo", "hi"), 0.0, increasing=True, unit="mm/h",
    help="rain rates the mixture puts probability on")
WINDOW_REL = Param("window_rel", 0.05, 0.0, help="relative half-width of the error window (+-max(rel*y, floor))")
WINDOW_FLOOR_MMH = Param("window_floor_mmh", 5.0, 0.0, minimum_open=True, unit="mm/h",
                         help="smallest half-width of the error window")

# ---- evaluation ------------------------------------------------------------------------------

CUTOFF = Param("cutoff", 0.25, 0.0, 1.0, minimum_open=True,
               help="error-probability cutoff: predictions below it are kept (1: all of them)")
#: The paper's cutoffs (Table I): below 25 % and below 10 % error probability.
DEFAULT_CUTOFFS: tuple[float, ...] = (0.25, 0.10)

DATASET_PARAMS = (CROP_SIZE_M, Z_MIN_M, Z_MAX_M, DURATION_S, STEP_S, NOISE, VOXEL_M, STATIC_FRACTION,
                  MAP_DISTANCE_M, EXCLUDE_BOX_M, INTENSITY_MIN, INTENSITY_MAX)


def check_exclude_boxes(values: Any, where: str = "") -> tuple[tuple[float, ...], ...]:
    """Exclusion boxes as a tuple of 6-tuples (m), each obeying :data:`EXCLUDE_BOX_M` with every
    minimum below its maximum, at most :data:`MAX_EXCLUDE_BOXES`; ConfigError naming ``where``."""
    prefix = f"{where}: " if where else ""
    if not isinstance(values, (list, tuple)):
        raise ConfigError(f"{prefix}'exclude_boxes' must be a list of [x_min, y_min, z_min, x_max, y_max, z_max]")
    if len(values) > MAX_EXCLUDE_BOXES:
        raise ConfigError(f"{prefix}at most {MAX_EXCLUDE_BOXES} exclusion boxes, got {len(values)}")
    out = []
    for i, box in enumerate(values):
        if not isinstance(box, (list, tuple)) or len(box) != 6 or not all(EXCLUDE_BOX_M.ok(v) for v in box):
            raise ConfigError(f"{prefix}exclude_boxes[{i}] must be 6 numbers [x_min, y_min, z_min, x_max, y_max, "
                              f"z_max], each {EXCLUDE_BOX_M.rule()} m, got {box!r}")
        b = tuple(float(v) for v in box)
        bad = [axis for axis, lo, hi in zip("xyz", b[:3], b[3:]) if not lo < hi]
        if bad:
            raise ConfigError(f"{prefix}exclude_boxes[{i}] = {list(b)}: {', '.join(bad)}_min must be below "
                              f"{', '.join(bad)}_max")
        out.append(b)
    return tuple(out)


def check_intensity_range(lo: Any, hi: Any, where: str = "") -> tuple[float | None, float | None]:
    """``(intensity_min, intensity_max)``, each None or obeying :data:`INTENSITY_MIN` /
    :data:`INTENSITY_MAX`, and min <= max when both are given; ConfigError naming ``where``."""
    lo = None if lo is None else INTENSITY_MIN.check(lo, where)
    hi = None if hi is None else INTENSITY_MAX.check(hi, where)
    if lo is not None and hi is not None and lo > hi:
        raise ConfigError(f"{where + ': ' if where else ''}intensity_min ({lo:g}) must not be above intensity_max "
                          f"({hi:g})")
    return lo, hi
MODEL_PARAMS = (DEPTH, DEGREE, MAX_ITER, TOL, MODEL_SEED, WINDOW_REL, WINDOW_FLOOR_MMH)


@dataclass(frozen=True)
class DatasetSettings:
    """The one dataset-settings type: the user's choices of a dataset, apart from the session's files.

    The inspector keys its caches with it, the experiments name a run's dataset with it, and
    :meth:`rainfall_core.dataset.DatasetConfig.from_settings` resolves it on a session.

    Attributes:
        session_id: the inspector's id of the session (None: the problem it was given, or, in
            an experiment, the experiment's session).
        crop_size_m, duration_s, step_s: see :data:`CROP_SIZE_M`, :data:`DURATION_S`, :data:`STEP_S`.
        noise: see :data:`NOISE`; None: the session's ``[features]`` choice.
        platforms: only the recordings of these platforms (:data:`PLATFORMS`: every recording).
        exclude_boxes: exclusion boxes, sensor frame, m (:func:`check_exclude_boxes`); None: the
            session's ``[features]`` boxes; ``()``: none.
        intensity_min, intensity_max: kept intensity range (:func:`check_intensity_range`); None:
            the session's ``[features]`` choice (give 0 and 255 to keep every intensity).

    Invalid gate values raise :class:`ConfigError` on construction; lists become tuples (the
    settings are a cache key).
    """

    session_id: str | None = None
    crop_size_m: float = CROP_SIZE_M.default
    duration_s: float = DURATION_S.default
    noise: str | None = NOISE.default
    step_s: float = STEP_S.default
    platforms: tuple[str, ...] = PLATFORMS
    #: Given as any sequence of 6-number sequences; stored as a tuple of 6-tuples (``__post_init__``).
    exclude_boxes: Sequence[Sequence[float]] | None = None
    intensity_min: float | None = None
    intensity_max: float | None = None

    def __post_init__(self) -> None:
        if self.exclude_boxes is not None:
            object.__setattr__(self, "exclude_boxes", check_exclude_boxes(self.exclude_boxes, "dataset settings"))
        lo, hi = check_intensity_range(self.intensity_min, self.intensity_max, "dataset settings")
        object.__setattr__(self, "intensity_min", lo)
        object.__setattr__(self, "intensity_max", hi)

    def with_overrides(self, **changes: Any) -> DatasetSettings:
        """These settings with each field given a value (not None) replaced: the one rule by which
        a request's or a view's fields go over the settings in force (None: keep it). The new
        settings are checked on construction."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    @property
    def gate_overridden(self) -> bool:
        """Whether the settings choose exclusion boxes or an intensity bound (else: the manifest's)."""
        return self.exclude_boxes is not None or self.intensity_min is not None or self.intensity_max is not None

    def gate_overrides(self) -> dict[str, Any]:
        """The gate keys the settings choose, as ``[features]`` keys (empty: the manifest's gate)."""
        out: dict[str, Any] = {}
        if self.exclude_boxes is not None:
            out["exclude_boxes"] = [list(b) for b in self.exclude_boxes]
        if self.intensity_min is not None:
            out["intensity_min"] = self.intensity_min
        if self.intensity_max is not None:
            out["intensity_max"] = self.intensity_max
        return out

    def as_dict(self) -> dict[str, Any]:
        """What the API reports and model files record (``extra["dataset"]``); the gate keys only
        when set, so records of the manifest's gate read as before."""
        return {"session_id": self.session_id, "crop_size_m": self.crop_size_m, "duration_s": self.duration_s,
                "noise": self.noise, **self.gate_overrides()}

    def gate_key(self) -> tuple:
        """The gate part of :meth:`features_key` (empty when the manifest's gate is used)."""
        if not self.gate_overridden:
            return ()
        return (("gate", self.exclude_boxes, self.intensity_min, self.intensity_max),)

    def features_key(self) -> tuple:
        """Settings with equal keys give the same regression problem (on one session). The gate
        enters only when set: keys of settings without it stay what they were."""
        return (round(self.duration_s, 6), round(self.crop_size_m, 6), round(self.step_s, 6), self.noise,
                self.platforms, *self.gate_key())


def _whole_frames(seconds: float, rate_hz: float, key: str, minimum: int, where: str) -> int:
    frames = seconds * rate_hz
    if abs(frames - round(frames)) > 1e-6 or round(frames) < minimum:
        prefix = f"{where}: " if where else ""
        raise ConfigError(f"{prefix}{key} = {seconds:g} s is not a whole number of frames at {rate_hz:g} Hz "
                          f"(at least {minimum})")
    return int(round(frames))


def window_frames(duration_s: float, rate_hz: float, where: str = "") -> int:
    """Frames J of a window of ``duration_s`` at ``rate_hz``: a whole number, at least
    :data:`MIN_WINDOW_FRAMES` (ConfigError naming ``where`` and ``duration_s``)."""
    return _whole_frames(duration_s, rate_hz, DURATION_S.key, MIN_WINDOW_FRAMES, where)


def step_frames(step_s: float, rate_hz: float, where: str = "") -> int:
    """Frames between window starts: a whole number, at least :data:`MIN_STEP_FRAMES`."""
    return _whole_frames(step_s, rate_hz, STEP_S.key, MIN_STEP_FRAMES, where)


def check_voxel_grid(extent_m: Iterable[float], voxel_m: float, where: str = "") -> int:
    """Voxels of side ``voxel_m`` in a box of ``extent_m`` (x, y, z sizes, m): at most
    :data:`MAX_VOXELS` (ConfigError naming ``where``, the voxel and the box)."""
    extent = [float(e) for e in extent_m]
    count = 1
    for e in extent:
        count *= max(math.ceil(float(e) / voxel_m - 1e-9), 1)
    if count > MAX_VOXELS:
        prefix = f"{where}: " if where else ""
        raise ConfigError(f"{prefix}{VOXEL_M.key} = {voxel_m:g} m cuts the {' x '.join(f'{e:g}' for e in extent)} m "
                          f"crop box into {count:,} voxels (at most {MAX_VOXELS:,}): give a larger voxel_m")
    return count


def check_cutoffs(values: Any, where: str = "") -> tuple[float, ...]:
    """A non-empty list of cutoffs, each obeying :data:`CUTOFF` (ConfigError naming ``where``)."""
    out = tuple(CUTOFF.check(v, where) for v in values)
    if not out:
        raise ConfigError(f"{where + ': ' if where else ''}give at least one cutoff")
    return out


def describe() -> dict[str, Any]:
    """Every setting's rule as JSON (``/api/config`` serves it; the page and viewer read it)."""
    params = {p.key: p.as_dict() for p in (*DATASET_PARAMS, *MODEL_PARAMS, CUTOFF)}
    return {"params": params,
            "frame_features": {"default": list(FRAME_FEATURES), "choices": list(FRAME_FEATURE_NAMES)},
            "prior": list(PRIOR.default), "support_mmh": list(SUPPORT_MMH.default),
            "cutoffs": list(DEFAULT_CUTOFFS),
            "max_thresholds": MAX_THRESHOLDS, "max_exclude_boxes": MAX_EXCLUDE_BOXES}
