"""Model settings from TOML (``[model]`` section), e.g. ``sample_configs/primary.toml``::

    [model]
    depth = 2
    degree = 2
    max_iter = 1000
    tol = 1e-6
    prior = [1.0, 1.0, 1.0, 1.0]     # a0 b0 (weight precision), c0 d0 (noise precision)
    seed = 0
    support_mmh = [0.0, 400.0]
    window_rel = 0.05
    window_floor_mmh = 5.0

    [model.thresholds]               # level order, one entry per depth
    depth_1 = [20.0]
    depth_2 = [20.0, 10.0, 40.0]
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from rainfall_core import settings as S
from rainfall_core.config import Section, load_toml
from rainfall_core.errors import ConfigError
from rainfall_core.model import tree
from rainfall_core.model.moe import MixtureOfExperts


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to build an untrained :class:`MixtureOfExperts`: the one model-settings type
    (model configs, experiment runs, the inspector's training requests and ``rainfall tune``).

    ``thresholds`` maps depth -> level-order thresholds (mm/h); depth 0 needs none. Defaults and
    bounds: :mod:`rainfall_core.settings`. Two configs are equal (and hash equal) when they build
    the same model: see :meth:`key`.
    """

    depth: int = S.DEPTH.default
    thresholds: dict[int, tuple[float, ...]] = field(default_factory=lambda: dict(tree.PRESETS["primary"]))
    degree: int = S.DEGREE.default
    max_iter: int = S.MAX_ITER.default
    tol: float = S.TOL.default
    prior: tuple[float, float, float, float] = S.PRIOR.default
    seed: int = S.MODEL_SEED.default
    support_mmh: tuple[float, float] = S.SUPPORT_MMH.default
    window_rel: float = S.WINDOW_REL.default
    window_floor_mmh: float = S.WINDOW_FLOOR_MMH.default
    source: str = field(default="built-in primary settings", compare=False)

    def key(self) -> tuple:
        """What the built model depends on (the thresholds of the other depths do not count)."""
        thr = self.thresholds.get(self.depth, ()) if self.depth else ()
        return (self.depth, tuple(thr), self.degree, self.max_iter, self.tol, tuple(self.prior), self.seed,
                tuple(self.support_mmh), self.window_rel, self.window_floor_mmh)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ModelConfig) and self.key() == other.key()

    def __hash__(self) -> int:
        return hash(self.key())

    @property
    def tree_thresholds(self) -> tuple[float, ...]:
        """The level-order thresholds of :attr:`depth` (ConfigError if the config has none)."""
        return self.thresholds_for(self.depth)

    def thresholds_for(self, depth: int) -> tuple[float, ...]:
        """Thresholds for ``depth`` from the config; ConfigError if it has none."""
        if depth == 0:
            return ()
        if depth not in self.thresholds:
            have = ", ".join(str(d) for d in sorted(self.thresholds) if d) or "none"
            raise ConfigError(f"{self.source}: no thresholds for depth {depth} (the config has depths {have}); "
                              f"add [model.thresholds] depth_{depth} = [...] or pass --thresholds")
        return self.thresholds[depth]

    def build(self, *, depth: int | None = None, thresholds: Sequence[float] | None = None) -> MixtureOfExperts:
        """An untrained model; ``thresholds`` alone fixes the depth (2^D - 1 values)."""
        if thresholds is not None:
            inferred = tree.depth_for(len(thresholds))
            if depth is not None and depth != inferred:
                raise ConfigError(f"depth {depth} needs {2 ** depth - 1} thresholds, got {len(thresholds)}")
            depth = inferred
        else:
            depth = self.depth if depth is None else depth
            thresholds = self.thresholds_for(depth)
        return MixtureOfExperts(depth, thresholds, degree=self.degree, max_iter=self.max_iter, tol=self.tol,
                                prior=self.prior, seed=self.seed, support=self.support_mmh,
                                window_rel=self.window_rel, window_floor_mmh=self.window_floor_mmh)

    def with_overrides(self, **changes: Any) -> ModelConfig:
        return replace(self, **changes)

    @classmethod
    def like(cls, model: MixtureOfExperts, *, source: str = "") -> ModelConfig:
        """The settings that build an untrained copy of ``model`` (its tree, degree, prior,
        iterations, seed, support and error window): to train it again on other data."""
        config = cls(degree=model.degree, max_iter=model.max_iter, tol=model.tol, prior=model.prior,
                     seed=model.seed, support_mmh=(float(model.support[0]), float(model.support[1])),
                     window_rel=model.window_rel, window_floor_mmh=model.window_floor_mmh,
                     source=source or f"like a depth-{model.depth} model")
        return config.with_tree(model.depth, list(model.thresholds))

    def with_tree(self, depth: int, thresholds: Sequence[float]) -> ModelConfig:
        """This config with a tree of ``depth`` and its level-order ``thresholds`` (validated)."""
        S.DEPTH.check(depth, "model")
        values = tree.validate_thresholds(thresholds, depth)
        return replace(self, depth=depth, thresholds={**self.thresholds, depth: values} if depth else self.thresholds)


def parse_model_section(section: Section) -> ModelConfig:
    """Parse a ``[model]`` table (unknown keys rejected by name), the one dialect of model configs,
    ``rainfall tune`` configs and experiment configs.

    ``threshold_preset`` (``primary`` | ``secondary``, default primary) gives the paper's
    thresholds per depth; ``[model.thresholds] depth_N = [...]`` (level order) replaces those of
    depth N. Every list is checked (count and order) here, before any long work.
    """
    preset = section.str("threshold_preset", "primary", choices=tuple(tree.PRESETS))
    thr_sec = section.sub("thresholds")
    thresholds: dict[int, tuple[float, ...]] = dict(tree.PRESETS[preset])
    for key in list(thr_sec.table):
        match = re.fullmatch(r"depth_(\d+)", key)
        if not match:
            hint = f" (write depth_{key} = [...])" if key.isdigit() else ""
            raise ConfigError(f"{thr_sec.where}: unknown key '{key}'{hint} (expected depth_1, depth_2, ...)")
        depth = int(match.group(1))
        if not 1 <= depth <= (S.DEPTH.maximum or 0):
            raise ConfigError(f"{thr_sec.where}: '{key}': depth must be {S.DEPTH.rule()} and >= 1")
        values = thr_sec.floats(key, positive=True)
        try:
            thresholds[depth] = tree.validate_thresholds(values, depth)
        except ConfigError as exc:
            raise ConfigError(f"{thr_sec.where}: '{key}': {exc}") from None
    thr_sec.reject_unknown()
    cfg = ModelConfig(
        depth=S.DEPTH.read(section), thresholds=thresholds, degree=S.DEGREE.read(section),
        max_iter=S.MAX_ITER.read(section), tol=S.TOL.read(section),
        prior=S.PRIOR.read(section), seed=S.MODEL_SEED.read(section), support_mmh=S.SUPPORT_MMH.read(section),
        window_rel=S.WINDOW_REL.read(section), window_floor_mmh=S.WINDOW_FLOOR_MMH.read(section),
        source=section.where,
    )
    section.reject_unknown()
    if cfg.depth > 0:
        cfg.thresholds_for(cfg.depth)  # the configured depth must have thresholds
    return cfg


def load_model_config(path: str | os.PathLike[str]) -> ModelConfig:
    """Read the ``[model]`` section of a TOML file (other sections are left to their owners)."""
    raw = load_toml(path)
    return parse_model_section(Section(raw.get("model", {}), f"{path} [model]"))

