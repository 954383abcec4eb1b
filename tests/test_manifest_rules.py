"""A manifest's [features] obeys the same rules as a request: the settings home's bounds, one
minimum for a whole number of frames, the voxel grid's size; the crop sweep reads the crop rule."""

from __future__ import annotations

from dataclasses import replace

import pytest

from rainfall_core import settings as S
from rainfall_core.dataset import DatasetConfig
from rainfall_core.errors import ConfigError
from rainfall_core.io.session import load_session

BOX = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]


@pytest.fixture(scope="module")
def session(sim_session_dir):
    return load_session(sim_session_dir)


def _manifest(session, **features):
    return replace(session, feature_defaults={**session.feature_defaults, **features})


@pytest.mark.parametrize("features, message", [
    ({"exclude_boxes": [BOX] * (S.MAX_EXCLUDE_BOXES + 1)}, f"at most {S.MAX_EXCLUDE_BOXES} exclusion boxes"),
    ({"exclude_boxes": [[-1, -1, -1, 1, 1, 500]]}, r"exclude_boxes\[0\] must be 6 numbers .*<= 100 m"),
    ({"intensity_min": 300.0}, r"'intensity_min' must be >= 0 and <= 255, got 300"),
    ({"noise": "background", "voxel_m": 0.0005}, r"'voxel_m' must be >= 0.01"),
    ({"noise": "background", "voxel_m": 0.02, "crop_size_m": 100.0}, r"voxel_m = 0.02 m cuts .* voxels"),
    ({"duration_s": 0.1}, r"duration_s = 0.1 s is not a whole number of frames at 10 Hz \(at least 2\)"),
    ({"step_s": 0.05}, r"step_s = 0.05 s is not a whole number of frames at 10 Hz \(at least 1\)"),
])
def test_a_manifest_breaking_a_rule_is_refused_naming_file_key_and_rule(session, features, message) -> None:
    with pytest.raises(ConfigError, match=message) as exc:
        DatasetConfig.from_session(_manifest(session, **features))
    assert "[features]" in str(exc.value) and str(session.manifest_path) in str(exc.value)


def test_the_rules_themselves() -> None:
    assert S.window_frames(0.2, 10.0) == 2 and S.step_frames(0.1, 10.0) == 1
    with pytest.raises(ConfigError, match=r"\(at least 2\)"):
        S.window_frames(0.1, 10.0)  # one frame: every std feature would be 0
    assert S.check_voxel_grid((10.0, 10.0, 5.0), 0.1) == 100 * 100 * 50
    with pytest.raises(ConfigError, match="voxels"):
        S.check_voxel_grid((100.0, 100.0, 5.0), 0.01)


def test_the_crop_sweep_takes_every_size_the_crop_box_takes(trained_state) -> None:
    from app.crop_sweep import CropSweeps
    from rainfall_core.errors import DataError

    sweeps = CropSweeps(trained_state)
    with pytest.raises(DataError, match=r"must be > 0 and <= 100 m, got \[120.0\]"):
        sweeps.submit(None, [10.0, 120.0])
