"""Shared pytest fixtures."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session", autouse=True)
def _cache_root(tmp_path_factory: pytest.TempPathFactory):
    """Every cache of the library (frame tables, MST tables, simulated sessions, the demo session)
    goes to this test session's temporary folder, never to the user's ~/.cache: a session-scoped
    autouse fixture runs before every other fixture, module-scoped ones included."""
    root = tmp_path_factory.getbasetemp() / "rainfall-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LIDAR_RAINFALL_CACHE", str(root))
        yield root


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: tests are reproducible."""
    return np.random.default_rng(12345)


# A tiny simulated session for the tests of other parts (dashboard, viewer, experiments): the
# VLS-128 in the rain hall at 5, 15, 30 and 50 mm/h (one expert range each for the default depth-2
# thresholds), 50 s per segment, raw cloud cropped and thinned. The disdrometer logs every 0.5 s
# so that the ground-truth filter's 10-sample trim at each segment end leaves 40 s per segment:
# 10 s of validation in the middle and 15 s of training on either side. The rain is kept calm (2 %
# fluctuation, no local component at the disdrometer, no drop-counting noise, which 0.5 s readings
# through a 54 cm^2 beam would make large) so that these small sessions give clean problems.
SIM_FIXTURE_PRESET = """
[simulation]
name = "sim-fixture"
sensor = "vls128"
scene = "hall"
seed = 11
start_time_s = 1772582400.0
transition_s = 4.0
gap_s = 10.0

[rain]
fluctuation_rel = 0.02
fluctuation_time_s = 10.0
local_fluctuation_rel = 0.0

[disdrometer]
interval_s = 0.5
accuracy_rel = 0.05
counting_noise = false

[output]
raw_cloud = "cropped"
raw_crop_size_m = 20.0
raw_decimation = 8
validation_s = 10.0

[[recordings]]
name = "stationary"
platform = "stationary"
rates_mmh = [5.0, 15.0, 30.0, 50.0]
segment_duration_s = 50.0
"""


@pytest.fixture(scope="session")
def sim_session_dir(tmp_path_factory: pytest.TempPathFactory):
    """Path of a tiny simulated session directory (session.toml, disdrometer.csv, bags/)."""
    from rainfall_core.simulation import load_preset, simulate_session

    root = tmp_path_factory.mktemp("sim-session")
    preset_path = root / "preset.toml"
    preset_path.write_text(SIM_FIXTURE_PRESET, encoding="utf-8")
    out = root / "session"
    simulate_session(load_preset(preset_path), out, progress=False)
    return out


@pytest.fixture(scope="module")
def trained_state(sim_session_dir):
    """An inspector state over the simulated session with the default model (the paper's primary
    settings, named "default") trained on its default dataset and active; one per test module,
    so that a module's changes (other models, crop boxes) never leak into another."""
    from app.state import InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig

    state = InspectorState([load_session(sim_session_dir)])
    state.train(ModelConfig(), state.default_settings(), name="default", activate=True)
    yield state
    state.close()
