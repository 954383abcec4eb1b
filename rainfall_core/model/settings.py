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

from rainfall_core.config import Section, load_toml
from rainfall_core.errors import ConfigError
from rainfall_core.model import tree
from rainfall_core.model.moe import MixtureOfExperts


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to build an untrained :class:`MixtureOfExperts`.

    ``thresholds`` maps depth -> level-order thresholds (mm/h); depth 0 needs none.
    """

    depth: int = 2
    thresholds: dict[int, tuple[float, ...]] = field(default_factory=lambda: dict(tree.PRESETS["primary"]))
    degree: int = 2
    max_iter: int = 1000
    tol: float = 1e-6
    prior: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    seed: int = 0
    support_mmh: tuple[float, float] = (0.0, 400.0)
    window_rel: float = 0.05
    window_floor_mmh: float = 5.0
    source: str = "built-in primary settings"

    def thresholds_for(self, depth: int) -> tuple[float, ...]:
        """Thresholds for ``depth`` from the config; ConfigError if it has none."""
        if depth == 0:
            return ()
        if depth not in self.thresholds:
            have = ", ".join(str(d) for d in sorted(self.thresholds)) or "none"
            raise ConfigError(f"{self.source}: no thresholds for depth {depth} (the config has depths {have}); "
                              "add [model.thresholds] depth_N or pass --thresholds")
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


def parse_model_section(section: Section) -> ModelConfig:
    """Parse a ``[model]`` table (unknown keys rejected by name)."""
    d = ModelConfig()
    thr_sec = section.sub("thresholds")
    thresholds: dict[int, tuple[float, ...]] = {}
    for key in list(thr_sec.table):
        match = re.fullmatch(r"depth_(\d+)", key)
        if not match:
            raise ConfigError(f"{thr_sec.where}: unknown key '{key}' (expected depth_1, depth_2, ...)")
        depth = int(match.group(1))
        values = thr_sec.floats(key, positive=True)
        try:
            thresholds[depth] = tree.validate_thresholds(values, depth)
        except ConfigError as exc:
            raise ConfigError(f"{thr_sec.where}: '{key}': {exc}") from None
    thr_sec.reject_unknown()
    support = parse_support(section, d.support_mmh)
    prior = section.floats("prior", default=d.prior, positive=True)
    if len(prior) != 4:
        raise ConfigError(f"{section.where}: 'prior' must be [a0, b0, c0, d0], got {list(prior)}")
    cfg = ModelConfig(
        depth=section.int("depth", default=d.depth, minimum=0, maximum=8),
        thresholds=thresholds or dict(d.thresholds),
        degree=section.int("degree", default=d.degree, minimum=0, maximum=4),
        max_iter=section.int("max_iter", default=d.max_iter, minimum=1),
        tol=section.float("tol", default=d.tol, positive=True),
        prior=prior,  # type: ignore[arg-type]
        seed=section.int("seed", default=d.seed, minimum=0),
        support_mmh=support,  # type: ignore[arg-type]
        window_rel=section.float("window_rel", default=d.window_rel, minimum=0.0),
        window_floor_mmh=section.float("window_floor_mmh", default=d.window_floor_mmh, positive=True),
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


def parse_support(section: Section, default: tuple[float, float]) -> tuple[float, float]:
    """``support_mmh = [lo, hi]`` of a ``[model]`` table (0 <= lo < hi), or ``default``."""
    support = section.floats("support_mmh", default=default)
    if len(support) != 2 or not 0 <= support[0] < support[1]:
        raise ConfigError(f"{section.where}: 'support_mmh' must be [lo, hi] with 0 <= lo < hi, got {list(support)}")
    return float(support[0]), float(support[1])
