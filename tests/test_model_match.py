"""The one rule of model/feature match (rainfall_core.model_match) and where the inspector
applies it: records, differences in words, timelines without a posterior, model files."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rainfall_core.model_match import (
    complete_record,
    dataset_record,
    default_record,
    differences,
    mismatch_note,
    record_of_model_extra,
)


def test_equal_records_have_no_difference_and_each_setting_is_named_in_words() -> None:
    a = default_record()
    assert differences(a, dict(a)) == ()
    assert differences(a, {**a, "crop_size_m": 10.0 + 1e-9}) == ()  # through JSON and back
    b = {**a, "crop_size_m": 15.0, "z_max_m": 3.0, "duration_s": 5.0, "step_s": 0.5, "noise": "background",
         "exclude_boxes": [[-2, -1, -2, 2, 1, 0.1]], "intensity_max": 200.0,
         "features": ["mean_count", "std_count"]}
    d = differences(a, b)
    assert [x.key for x in d] == ["crop_size_m", "z_range", "duration_s", "step_s", "noise", "exclude_boxes",
                                  "intensity_range", "features"]
    words = {x.key: (x.model, x.features) for x in d}
    assert words["crop_size_m"] == ("a 10 m box", "15 m")
    assert words["z_range"] == ("z -1..4 m", "z -1..3 m")
    assert words["duration_s"] == ("10 s windows", "5 s")
    assert words["noise"] == ("noise extraction 'none'", "'background'")
    assert words["exclude_boxes"] == ("no exclusion box", "1 exclusion box [-2, -1, -2, 2, 1, 0.1]")
    assert words["intensity_range"] == ("every intensity", "intensity -inf..200")
    assert words["features"] == ("features count, intensity, range, mst", "features count")
    note = mismatch_note("m1", d[:1])
    assert note == "model m1 was trained with a 10 m box; the view shows 15 m"


def test_only_the_keys_both_records_state_are_compared() -> None:
    a = default_record()
    assert differences(a, {"crop_size_m": 10.0}) == ()
    assert [x.key for x in differences(a, {"crop_size_m": 12.0, "noise": "none"})] == ["crop_size_m"]
    # a file of older code records less: the rest comes from the base (the session's settings)
    full = complete_record({"crop_size_m": 15.0, "exclude_boxes": None}, a)
    assert full["crop_size_m"] == 15.0 and full["exclude_boxes"] == [] and full["z_min_m"] == -1.0
    names = ["mean_count", "std_count"]
    rec = record_of_model_extra({"dataset": {"duration_s": 5.0}}, a, names)
    assert rec["duration_s"] == 5.0 and rec["features"] == names
    assert record_of_model_extra({"dataset": "nonsense"}, a) == complete_record(None, a)


def test_dataset_record_of_a_config_is_complete(sim_session_dir) -> None:
    from rainfall_core.dataset import DatasetConfig

    cfg = DatasetConfig.load(sim_session_dir, crop_size_m=12.0, exclude_boxes=[[0, 0, 0, 1, 1, 1]],
                             intensity_min=1.0, intensity_max=100.0)
    rec = dataset_record(cfg)
    assert set(rec) == set(default_record())
    assert rec["crop_size_m"] == 12.0 and rec["exclude_boxes"] == [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]
    assert (rec["intensity_min"], rec["intensity_max"]) == (1.0, 100.0)
    assert rec["features"] == list(cfg.feature_names)


def test_a_timeline_of_other_features_has_no_posterior_only_the_difference(trained_state) -> None:
    state = trained_state
    base = state.default_settings()
    same = state.timeline(base, "stationary")
    assert same.mismatch == () and np.isfinite(same.prediction_mmh).any()
    other = state.timeline(replace(base, crop_size_m=8.0), "stationary")
    assert [d.key for d in other.mismatch] == ["crop_size_m"]
    assert np.isnan(other.prediction_mmh).all() and np.isnan(other.error_prob).all()
    assert other.model_id == state.active_model_id  # the model it would have been, named in the note
    assert set(np.unique(same.kind)) <= {"kept", "trimmed", "transition"}


def test_model_files_record_their_whole_dataset_and_are_compared_by_it(trained_state, tmp_path) -> None:
    from app.model_match import check
    from rainfall_core.model import read_model_metadata, save_model

    state = trained_state
    entry = state.model()
    extra = {"dataset": state.dataset_extra(entry)}
    for key in ("crop_size_m", "z_min_m", "z_max_m", "duration_s", "step_s", "noise", "exclude_boxes",
                "intensity_min", "intensity_max", "features"):
        assert key in extra["dataset"], key
    session_root = state.session(state.session_ids[0]).root
    path = session_root / "m-z.rfm"
    try:
        extra["dataset"]["z_max_m"] = 3.0  # trained with a lower box than the session's
        save_model(entry.model, path, extra=extra)
        assert read_model_metadata(path)["extra"]["dataset"]["z_max_m"] == 3.0
        loaded = state.load_model_file(state.session_ids[0], "m-z.rfm")
        report = check(state, state.default_settings(), loaded.id)
        assert not report.ok and [d.key for d in report.differences] == ["z_range"]
        assert report.note.endswith("was trained with z -1..3 m; the view shows z -1..4 m")
        assert entry.id in report.matching and loaded.id not in report.matching
    finally:
        path.unlink(missing_ok=True)


def test_train_matching_trains_the_same_tree_on_the_new_settings(trained_state) -> None:
    from app.model_match import check, train_matching

    state = trained_state
    first = state.active_model_id
    settings = replace(state.default_settings(), crop_size_m=8.0)
    assert not check(state, settings).ok
    job = train_matching(state, settings, activate=False)
    job.future.result(timeout=300)
    assert job.status == "done", job.error
    new = state.model(job.model_id)
    assert new.thresholds == state.model(first).thresholds and new.settings.crop_size_m == 8.0
    report = check(state, settings, first)
    assert report.matching == (new.id,) and check(state, settings, new.id).ok


def test_the_shared_cutoff_obeys_its_rule_and_tells_listeners(trained_state) -> None:
    from rainfall_core.errors import ConfigError
    from rainfall_core.settings import CUTOFF

    state = trained_state
    seen: list[float] = []
    state.on_cutoff_changed(seen.append)
    assert state.cutoff == CUTOFF.default
    try:
        assert state.set_cutoff(0.4) == 0.4 and seen == [0.4]
        with pytest.raises(ConfigError, match="'cutoff' must be > 0 and <= 1"):
            state.set_cutoff(0.0)
        assert state.cutoff == 0.4
    finally:
        state.set_cutoff(CUTOFF.default)
