"""A session plus a request -> one checked dataset: the one place that resolves a dataset.

A dataset is what a regression problem is built from: the session's recordings, the crop box
and z range, the window duration and step (whole frames, :func:`rainfall_core.settings.window_frames`),
the noise extraction, the point gate (exclusion boxes, intensity range) and the per-frame
features, every rule read from :mod:`rainfall_core.settings`.

* :func:`DatasetConfig.from_session` parses a ``[features]`` table (the session manifest's, or a
  dataset config's, with explicit overrides on top) into a :class:`DatasetConfig`;
* :class:`DatasetResolver` parses a session's ``[features]`` once and then resolves any
  :class:`~rainfall_core.settings.DatasetSettings` (the user's choices: crop box, duration,
  step, noise, platforms, gate) over it without parsing again: :func:`resolver_for` keeps one
  per session, and :meth:`DatasetConfig.from_settings` goes through it. The CLI, the inspector's
  API and views and the experiments resolve their datasets here (the live service, which has no
  session, checks its model's window by the same :mod:`rainfall_core.settings` rules).
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from rainfall_core import settings as S
from rainfall_core.config import Section
from rainfall_core.errors import ConfigError
from rainfall_core.features.frame import FRAME_FEATURES, check_feature_names
from rainfall_core.features.windows import window_feature_names
from rainfall_core.io.session import Session, load_session
from rainfall_core.preprocess.crop import CropBox
from rainfall_core.preprocess.exclusion import PointGate, parse_gate
from rainfall_core.preprocess.noise import NoiseSettings

#: Keys of ``[features]`` (manifest or dataset config) and of the overrides.
FEATURE_KEYS = ("noise", "crop_size_m", "z_min_m", "z_max_m", "duration_s", "step_s", "frame_features",
                "rain_labels", "label_field", "voxel_m", "static_fraction", "map_distance_m", "workers", "cache",
                "recordings", "exclude_boxes", "intensity_min", "intensity_max")


@dataclass(frozen=True, eq=False)
class DatasetConfig:
    """Everything that defines a regression problem built from a session.

    The resolved form of :class:`~rainfall_core.settings.DatasetSettings` (the user's choices,
    ``settings``): it holds those choices once and adds what the session resolves them into (the
    recordings of the chosen platforms, the crop box with the manifest's z range, the noise
    extraction with the manifest's parameters, the merged point gate) and what only a manifest or
    dataset config says (frame features, workers, cache). ``duration_s`` and ``step_s`` are the
    settings' own (properties), not copies.

    Attributes:
        session: the parsed manifest (bags, topics, segments, validation ranges).
        recordings: names of the recordings to use, in order.
        settings: the dataset settings this config resolves (duration and step of the windows,
            s: J = duration_s x frame rate; crop size, noise mode and gate as chosen, None: the
            manifest's, resolved in ``box``, ``noise`` and ``gate``). Two configs are equal when
            they make the same dataset (the settings' labels do not enter).
        box: the crop box (its size the settings' crop size, its z range the manifest's).
        noise: noise extraction settings (mode: the settings' or the manifest's).
        gate: exclusion boxes and intensity range applied to the noise points after the crop
            (:class:`rainfall_core.preprocess.exclusion.PointGate`).
        frame_features: per-frame feature names (window features are mean/std of each).
        workers: parallel processes (None: one per recording, at most the CPU count).
        cache: use the on-disk frame-table cache.
        cache_dir: where it lives (None: the user cache folder).
        allow_partial: read on past cloud messages a damaged bag cannot deliver and record the
            loss (``rainfall features --allow-partial``); by default such a bag stops the build
            with a :class:`BagError` naming bag, topic and position. Partial tables are never cached.
    """

    session: Session
    recordings: tuple[str, ...]
    settings: S.DatasetSettings = S.DatasetSettings()
    box: CropBox = CropBox()
    noise: NoiseSettings = NoiseSettings()
    gate: PointGate = PointGate()
    frame_features: tuple[str, ...] = FRAME_FEATURES
    workers: int | None = None
    cache: bool = True
    cache_dir: Path | None = field(default=None, compare=False)
    allow_partial: bool = False

    def _dataset(self) -> tuple:
        """What makes the dataset: equal configs make the same windows (the settings' labels, a
        session id or "the manifest's", do not enter; the values they resolve to do)."""
        return (self.session, self.recordings, self.box, self.duration_s, self.step_s, self.noise, self.gate,
                self.frame_features, self.workers, self.cache, self.allow_partial)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DatasetConfig):
            return NotImplemented
        return self._dataset() == other._dataset()

    __hash__ = None  # type: ignore[assignment]  # a session is not hashable

    @property
    def duration_s(self) -> float:
        """Sampling duration of a window, s (the settings')."""
        return self.settings.duration_s

    @property
    def step_s(self) -> float:
        """Distance between consecutive window starts, s (the settings')."""
        return self.settings.step_s

    @property
    def frames_per_window(self) -> int:
        return S.window_frames(self.duration_s, self.session.frame_rate_hz)

    @property
    def step_frames(self) -> int:
        return S.step_frames(self.step_s, self.session.frame_rate_hz)

    @property
    def feature_names(self) -> tuple[str, ...]:
        """Window feature names: ``mean_<f>, std_<f>`` per per-frame feature."""
        return window_feature_names(self.frame_features)

    @classmethod
    def from_session(cls, session: Session, *, recordings: Sequence[str] | None = None,
                     **overrides: Any) -> DatasetConfig:
        """The session's ``[features]`` defaults, with ``overrides`` (None values ignored) on top."""
        given = {k: v for k, v in overrides.items() if v is not None}
        table = {**session.feature_defaults, **given}
        if recordings is not None:
            table["recordings"] = list(recordings)
        return _parse(session, table, f"{session.manifest_path} [features]",
                      {k: given[k] for k in S.GATE_KEYS if k in given})

    @classmethod
    def from_settings(cls, session: Session, settings: S.DatasetSettings) -> DatasetConfig:
        """The config of :class:`~rainfall_core.settings.DatasetSettings` on ``session`` (its
        ``[features]`` for everything the settings do not choose)."""
        return resolver_for(session).resolve(settings)

    @classmethod
    def load(cls, path: str | os.PathLike[str], **overrides: Any) -> DatasetConfig:
        """From a session directory or a dataset config TOML (the manifest format), plus overrides."""
        return cls.from_session(load_session(path), **overrides)


def _parse(session: Session, table: dict[str, Any], where: str, gate_chosen: dict[str, Any]) -> DatasetConfig:
    """The config of a ``[features]`` table; ``gate_chosen``: the gate keys given over the
    manifest's (they are the settings' choice; the rest of the gate is the manifest's)."""
    sec = Section(table, where)
    # ``scene_extent_m`` belongs to the experiments runner (the largest crop box a scene allows);
    # it may sit in a manifest's [features] table and is not a feature option.
    sec._seen.update(k for k in table if k == "scene_extent_m")
    names = [r.name for r in session.recordings]
    recs = tuple(sec.strs("recordings", names))
    unknown = [r for r in recs if r not in names]
    if unknown:
        raise ConfigError(f"{where}: unknown recording(s) {', '.join(unknown)} (known: {', '.join(names)})")
    if not recs:
        raise ConfigError(f"{where}: no recordings selected")
    box = CropBox(size_m=S.CROP_SIZE_M.read(sec), z_min_m=S.Z_MIN_M.read(sec), z_max_m=S.Z_MAX_M.read(sec))
    noise = NoiseSettings(mode=S.NOISE.read(sec),
                          rain_labels=tuple(int(v) for v in sec.floats("rain_labels", S.RAIN_LABELS)),
                          label_field=sec.str("label_field", S.LABEL_FIELD),
                          voxel_m=S.VOXEL_M.read(sec), static_fraction=S.STATIC_FRACTION.read(sec),
                          map_distance_m=S.MAP_DISTANCE_M.read(sec))
    gate = parse_gate(sec._get("exclude_boxes", []), sec.float("intensity_min", None), sec.float("intensity_max", None),
                      where)
    frame_names = check_feature_names(sec.strs("frame_features", S.FRAME_FEATURES), where=f"{where} frame_features")
    workers = sec.int("workers", None, minimum=1)
    settings = S.DatasetSettings(None, crop_size_m=box.size_m, duration_s=S.DURATION_S.read(sec), noise=noise.mode,
                                 step_s=S.STEP_S.read(sec), **gate_chosen)
    cfg = DatasetConfig(session=session, recordings=recs, settings=settings, box=box, noise=noise, gate=gate,
                        frame_features=frame_names, workers=workers, cache=sec.bool("cache", True))
    sec.reject_unknown()
    return _checked(cfg, where)


def _checked(cfg: DatasetConfig, where: str) -> DatasetConfig:
    """``cfg`` once the rules between its settings hold (now, not deep inside a worker): whole
    frames of the window and the step, the voxel grid of a ``background`` extraction."""
    S.window_frames(cfg.duration_s, cfg.session.frame_rate_hz, where)
    S.step_frames(cfg.step_s, cfg.session.frame_rate_hz, where)
    if cfg.noise.mode == "background":
        S.check_voxel_grid(cfg.box.extent_m, cfg.noise.voxel_m, where)
    return cfg


class DatasetResolver:
    """A session's ``[features]``, parsed once, and the datasets of any settings over it.

    Attributes:
        session: the session.
        defaults: its ``[features]`` as a :class:`DatasetConfig` (ConfigError on construction
            naming the manifest and key when the table breaks a rule).
    """

    def __init__(self, session: Session) -> None:
        self.session = session
        self.where = f"{session.manifest_path} [features]"
        self.defaults = DatasetConfig.from_session(session)
        rng = self.defaults.gate.intensity_range
        # the manifest's own bounds (None: not given; a one-sided range keeps +-inf beyond it)
        self._intensity = ((None, None) if rng is None else
                           tuple(None if math.isinf(v) else float(v) for v in rng))
        self._lock = threading.Lock()
        self._resolved: dict[tuple, DatasetConfig] = {}

    def __getstate__(self) -> dict[str, Any]:
        # A session sent to a build process carries its resolver: without the lock and the memo.
        return {k: v for k, v in self.__dict__.items() if k not in ("_lock", "_resolved")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._resolved = {}

    def default_settings(self, session_id: str | None = None) -> S.DatasetSettings:
        """The settings the manifest chooses (crop box, duration, step, noise; its gate is implied)."""
        return replace(self.defaults.settings, session_id=session_id)

    def resolve(self, settings: S.DatasetSettings, *, recordings: Sequence[str] | None = None,
                frame_features: Sequence[str] | None = None, where: str = "dataset settings") -> DatasetConfig:
        """The checked dataset of ``settings`` on the session: the settings' crop size, duration,
        step, noise (None: the manifest's), platforms (every platform: the manifest's
        recordings) and gate keys (each one given replaces the manifest's, then the merged gate
        is checked) over the manifest's ``[features]``. ``recordings`` (by name) and
        ``frame_features`` replace the manifest's (a command line's or a model's choice).
        ConfigError naming the key and the rule (and the manifest, for a gate merged with its
        own; ``where`` names who chose the settings, e.g. a command's options). Each distinct
        request is resolved and checked once (kept for the session's life)."""
        key = (settings, None if recordings is None else tuple(recordings),
               None if frame_features is None else tuple(frame_features))
        with self._lock:
            found = self._resolved.get(key)
        if found is None:
            found = self._resolve(settings, *key[1:], where)
            with self._lock:
                if len(self._resolved) >= _MAX_RESOLVED:  # a long-running service sees many requests
                    self._resolved.pop(next(iter(self._resolved)))
                self._resolved[key] = found
        return found

    def _resolve(self, settings: S.DatasetSettings, recordings: tuple[str, ...] | None,
                 frame_features: tuple[str, ...] | None, where: str) -> DatasetConfig:
        d = self.defaults
        chosen = d.recordings
        if recordings is not None:
            names = [r.name for r in self.session.recordings]
            unknown = [r for r in recordings if r not in names]
            if unknown:
                raise ConfigError(f"{where}: unknown recording(s) {', '.join(unknown)} (known: {', '.join(names)})")
            chosen = recordings
        if set(settings.platforms) != set(S.PLATFORMS):  # of the chosen ones, or of every recording
            chosen = tuple(r.name for r in self.session.recordings if r.platform in settings.platforms
                           and (recordings is None or r.name in recordings))
        if not chosen:
            raise ConfigError(f"{where}: no {' or '.join(settings.platforms)} recordings in {self.where}")
        box = CropBox(size_m=S.CROP_SIZE_M.check(settings.crop_size_m, where), z_min_m=d.box.z_min_m,
                      z_max_m=d.box.z_max_m)
        noise = d.noise if settings.noise is None else replace(d.noise, mode=S.NOISE.check(settings.noise, where))
        gate = d.gate
        if settings.gate_overridden:
            lo = self._intensity[0] if settings.intensity_min is None else settings.intensity_min
            hi = self._intensity[1] if settings.intensity_max is None else settings.intensity_max
            boxes = ([b.as_list() for b in d.gate.exclusions] if settings.exclude_boxes is None
                     else settings.exclude_boxes)
            gate = parse_gate(boxes, lo, hi, f"{where}' gate with {self.where}")
        S.DURATION_S.check(settings.duration_s, where)
        S.STEP_S.check(settings.step_s, where)
        features = d.frame_features if frame_features is None else check_feature_names(
            frame_features, where=f"{where} frame_features")
        cfg = replace(d, recordings=chosen, settings=settings, box=box, noise=noise, gate=gate,
                      frame_features=features)
        return _checked(cfg, where)


#: Distinct requests a resolver keeps resolved (the oldest is dropped beyond).
_MAX_RESOLVED = 256


def frame_features_of(window_features: Sequence[str]) -> tuple[str, ...] | None:
    """The per-frame features behind window feature names (``mean_<f>, std_<f>`` each, the
    inverse of :func:`~rainfall_core.features.windows.window_feature_names`); None when the
    names are not such pairs (e.g. a model fitted on a problem's own columns)."""
    names = list(window_features)
    frame = tuple(n[len("mean_"):] for n in names[0::2] if n.startswith("mean_"))
    if not frame or window_feature_names(frame) != tuple(names):
        return None
    return frame


def settings_of_model_extra(extra: Any, base: S.DatasetSettings, *,
                            base_gate: dict[str, Any] | None = None) -> S.DatasetSettings:
    """The dataset settings a model file says it was trained on (its ``extra["dataset"]``: crop
    size, duration, step, noise and the gate keys it states), ``base`` for what it does not say
    or states unreadably (a file is not a request: a bad value falls back, it does not fail).

    ``base_gate``: the gate keys of ``base``'s dataset (its record): a file stating exactly that
    gate keeps ``base``'s (the cache keys of a session's own gate stay its default settings')."""
    ds = extra.get("dataset", {}) if isinstance(extra, dict) else {}
    if not isinstance(ds, dict):
        return base
    try:
        settings = replace(base, crop_size_m=float(ds.get("crop_size_m", base.crop_size_m)),
                           duration_s=float(ds.get("duration_s", base.duration_s)),
                           step_s=float(ds.get("step_s", base.step_s)),
                           noise=str(ds["noise"]) if ds.get("noise") is not None else base.noise)
    except (TypeError, ValueError):
        return base
    gate = {k: ds[k] for k in S.GATE_KEYS if ds.get(k) is not None}
    if base_gate is not None and all(gate[k] == base_gate.get(k) for k in gate):
        return settings
    if gate:
        try:
            settings = replace(settings, **gate)
        except (ConfigError, TypeError, ValueError):
            return settings
    return settings


_RESOLVER_ATTR = "_dataset_resolver"
_RESOLVERS_LOCK = threading.Lock()


def resolver_for(session: Session) -> DatasetResolver:
    """The one :class:`DatasetResolver` of ``session``: its ``[features]`` parsed once per session
    object (kept on the object, so it lives and dies with it; ``dataclasses.replace`` of a
    session, another manifest, gets its own)."""
    found = session.__dict__.get(_RESOLVER_ATTR)
    if found is not None:
        return found
    resolver = DatasetResolver(session)  # may raise: the manifest breaks a rule
    with _RESOLVERS_LOCK:
        found = session.__dict__.get(_RESOLVER_ATTR)
        if found is None:
            object.__setattr__(session, _RESOLVER_ATTR, resolver)  # a frozen dataclass: a cache, not a field
            found = resolver
    return found
