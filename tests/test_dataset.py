"""rainfall_core.dataset: a session plus the user's settings resolve to one checked dataset, the
session's [features] parsed once."""

from __future__ import annotations

from dataclasses import replace

import pytest

from rainfall_core import dataset
from rainfall_core import settings as S
from rainfall_core.dataset import DatasetConfig, resolver_for
from rainfall_core.errors import ConfigError
from rainfall_core.io.session import load_session

BOX = [-5.0, 0.0, -1.0, 5.0, 5.0, 4.0]


@pytest.fixture()
def session(sim_session_dir):
    s = load_session(sim_session_dir)  # a fresh object per test: its own resolver
    return replace(s, feature_defaults={**s.feature_defaults, "intensity_min": 0.0, "exclude_boxes": [BOX]})


def _reparsed(session, settings: S.DatasetSettings) -> DatasetConfig:
    """The former rule: the manifest's table with the settings merged in, parsed again."""
    recordings = None
    if set(settings.platforms) != set(S.PLATFORMS):
        recordings = [r.name for r in session.recordings if r.platform in settings.platforms]
    return DatasetConfig.from_session(session, recordings=recordings, crop_size_m=settings.crop_size_m,
                                      duration_s=settings.duration_s, step_s=settings.step_s, noise=settings.noise,
                                      **settings.gate_overrides())


@pytest.mark.parametrize("settings", [
    S.DatasetSettings("s"), S.DatasetSettings("s", crop_size_m=7.0, duration_s=5.0, step_s=2.0),
    S.DatasetSettings("s", noise="background"), S.DatasetSettings("s", noise=None),
    S.DatasetSettings("s", platforms=("stationary",)), S.DatasetSettings("s", exclude_boxes=[]),
    S.DatasetSettings("s", intensity_max=20.0), S.DatasetSettings("s", exclude_boxes=[[0, 0, 0, 1, 1, 1]]),
])
def test_the_resolver_gives_what_parsing_the_merged_table_gave(session, settings) -> None:
    assert resolver_for(session).resolve(settings) == _reparsed(session, settings)
    assert DatasetConfig.from_settings(session, settings) == _reparsed(session, settings)


def test_the_manifest_is_parsed_once_per_session(session, monkeypatch) -> None:
    calls: list[tuple] = []
    original = dataset._parse

    def counted(*args):
        calls.append(args)
        return original(*args)

    monkeypatch.setattr(dataset, "_parse", counted)
    for crop in (6.0, 8.0, 10.0, 12.0):
        DatasetConfig.from_settings(session, S.DatasetSettings("s", crop_size_m=crop, intensity_max=30.0))
    assert resolver_for(session).default_settings("s").crop_size_m == S.CROP_SIZE_M.default
    assert len(calls) == 1
    other = replace(session, feature_defaults={**session.feature_defaults, "crop_size_m": 12.0})
    assert resolver_for(other).default_settings("s").crop_size_m == 12.0 and len(calls) == 2


@pytest.mark.parametrize("settings, message", [
    (S.DatasetSettings("s", crop_size_m=0.0), r"'crop_size_m' must be > 0 and <= 100"),
    (S.DatasetSettings("s", duration_s=0.1), r"duration_s = 0.1 s is not a whole number of frames .*at least 2"),
    (S.DatasetSettings("s", noise="laser"), r"'noise' must be one of none, label, background, map"),
    (S.DatasetSettings("s", platforms=("moving",)), r"no moving recordings in .*session.toml \[features\]"),
])
def test_bad_settings_name_the_key_and_rule(session, settings, message) -> None:
    with pytest.raises(ConfigError, match=f"^dataset settings.*{message}"):
        DatasetConfig.from_settings(session, settings)


def test_a_gate_merged_with_the_manifests_names_both(session) -> None:
    # the manifest keeps intensities from 0; a maximum below that cannot hold
    manifest = replace(session, feature_defaults={**session.feature_defaults, "intensity_min": 50.0})
    with pytest.raises(ConfigError, match=r"dataset settings' gate with .*session.toml \[features\]: "
                                          r"intensity_min \(50\) must not be above intensity_max \(20\)"):
        DatasetConfig.from_settings(manifest, S.DatasetSettings("s", intensity_max=20.0))


def test_a_requests_fields_go_over_the_settings_in_force_by_one_rule() -> None:
    base = S.DatasetSettings("s", crop_size_m=7.0, exclude_boxes=[BOX], intensity_min=1.0)
    new = base.with_overrides(crop_size_m=None, duration_s=5.0, noise=None, exclude_boxes=[], intensity_max=None)
    assert new == replace(base, duration_s=5.0, exclude_boxes=()) and new.intensity_min == 1.0
    with pytest.raises(ConfigError, match="intensity_min"):
        base.with_overrides(intensity_min=300.0)  # checked as any settings are


def test_the_config_is_the_settings_resolved_and_each_request_is_resolved_once(session) -> None:
    settings = S.DatasetSettings("s", crop_size_m=8.0, duration_s=5.0, step_s=2.0, noise=None)
    cfg = resolver_for(session).resolve(settings)
    assert cfg.settings is settings and (cfg.duration_s, cfg.step_s) == (5.0, 2.0)  # the settings', not copies
    assert cfg.box.size_m == 8.0 and cfg.noise.mode == session.feature_defaults.get("noise", S.NOISE.default)
    assert resolver_for(session).resolve(S.DatasetSettings("s", crop_size_m=8.0, duration_s=5.0, step_s=2.0,
                                                           noise=None)) is cfg
    # the labels do not make another dataset: equal configs make the same windows
    assert cfg == resolver_for(session).resolve(replace(settings, session_id="other"))
    assert cfg != resolver_for(session).resolve(replace(settings, duration_s=4.0))


def test_a_command_line_chooses_recordings_and_a_model_its_frame_features(session) -> None:
    resolver = resolver_for(session)
    first = session.recordings[0].name
    cfg = resolver.resolve(resolver.default_settings(), recordings=[first], frame_features=["count", "height"])
    assert cfg.recordings == (first,) and cfg.feature_names == ("mean_count", "std_count", "mean_height",
                                                                 "std_height")
    with pytest.raises(ConfigError, match=r"unknown recording\(s\) nope"):
        resolver.resolve(resolver.default_settings(), recordings=["nope"])
    with pytest.raises(ConfigError, match="unknown per-frame feature"):
        resolver.resolve(resolver.default_settings(), frame_features=["colour"])


def test_a_model_files_dataset_is_read_by_one_rule() -> None:
    base = S.DatasetSettings("s", crop_size_m=10.0)
    extra = {"dataset": {"crop_size_m": 15.0, "duration_s": 5.0, "step_s": 2.0, "noise": "background",
                         "intensity_min": 10.0}}
    got = dataset.settings_of_model_extra(extra, base)
    assert got == replace(base, crop_size_m=15.0, duration_s=5.0, step_s=2.0, noise="background", intensity_min=10.0)
    # a gate equal to the base's own keeps the base's settings (their cache keys); unreadable values fall back
    assert dataset.settings_of_model_extra(extra, base, base_gate={"intensity_min": 10.0}).intensity_min is None
    assert dataset.settings_of_model_extra({"dataset": {"crop_size_m": "wide"}}, base) == base
    assert dataset.settings_of_model_extra({"dataset": {"intensity_min": 999.0}}, base) == base
    assert dataset.frame_features_of(["mean_count", "std_count", "mean_mst", "std_mst"]) == ("count", "mst")
    assert dataset.frame_features_of(["x0", "x1"]) is None


def test_a_session_with_its_resolver_goes_to_a_build_process(session) -> None:
    import pickle

    cfg = resolver_for(session).resolve(S.DatasetSettings("s", crop_size_m=6.0))
    again = pickle.loads(pickle.dumps(cfg))  # the isolated build worker receives configs so
    assert again == cfg and resolver_for(again.session).resolve(again.settings) == cfg
