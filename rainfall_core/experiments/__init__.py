"""The paper's parameter studies (Sec. IV-C, V; Table I; Figs. 1, 5, 6, 7).

- :mod:`.config`: experiment TOML -> frozen dataclasses, validated before any long work.
- :mod:`.runner`: session (simulated once into a cache, or the user's), features shared between
  runs, training, evaluation, timing measurements, progress.
- :mod:`.report`: ``results.json`` and ``table.md`` laid out as Table I.
- :mod:`.figures`: self-contained plotly HTML figures (PNG through headless chromium if present).
"""

from rainfall_core.experiments.config import ExperimentConfig, load_experiment_config
from rainfall_core.experiments.runner import run_experiment

__all__ = ["ExperimentConfig", "load_experiment_config", "run_experiment"]
