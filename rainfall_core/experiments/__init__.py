"""The paper's parameter studies (Sec. IV-C, V; Table I; Figs. 1, 5, 6, 7).

- :mod:`.config`: experiment TOML -> frozen dataclasses, validated before any long work.
- :mod:`.runner`: an experiment from end to end: session (simulated once into the shared cache,
  or the user's), problems, models, results, progress.
- :mod:`.planning`: which problems and models the runs need, and their frame tables up front.
- :mod:`.training`: training and scoring the distinct runs in worker processes.
- :mod:`.timing`: the timing table's measurements.
- :mod:`.report`: ``results.json`` and ``table.md`` laid out as Table I.
- :mod:`.figures`: self-contained plotly HTML figures (PNG through headless chromium if present).
"""

from rainfall_core.experiments.config import ExperimentConfig, load_experiment_config
from rainfall_core.experiments.runner import run_experiment

__all__ = ["ExperimentConfig", "load_experiment_config", "run_experiment"]
