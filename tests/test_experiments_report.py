"""table.md is laid out as the paper's Table I; numbers are formatted as the paper prints them."""

from __future__ import annotations

import json

from rainfall_core.experiments.report import (
    fmt_cell,
    fmt_rmse,
    paper_cells,
    render_table_md,
    write_results,
)


def cell(rmse, retention, n_kept):
    return {"rmse": rmse, "retention": retention, "n_kept": n_kept}


def run(label, value, train, val, parameter="depth"):
    """A run entry with hand-written metrics: train/val = (rmse, cell25, cell10, n)."""
    def split(m):
        rmse, c25, c10, n = m
        return {"n": n, "rmse": rmse, "mean_error_prob": 0.2, "cutoffs": {"0.25": cell(*c25), "0.1": cell(*c10)}}
    return {"label": label, "value": value, "parameter": parameter, "same_as": None,
            "n_train": train[3], "n_val": val[3], "metrics": {"train": split(train), "val": split(val)},
            "timing": {"train_s": 1.5}}


def results():
    return {
        "name": "t", "title": "Test set", "cutoffs": [0.25, 0.1], "paper_reference": "table1",
        "session": {"simulated": True, "dir": "/c/sim_primary-seed1-abc", "preset": "/x/sim_primary.toml",
                    "seed": 1, "sensor": "vls128"},
        "sweeps": [
            {"name": "depth", "title": "Tree depth experiments", "parameter": "depth",
             "static": "All data, sampling duration: 10 s, crop box: 10 m", "runs": ["d0", "d1"]},
            {"name": "crop", "title": "Crop box experiments", "parameter": "crop_size_m",
             "static": "Stationary data only, tree depth: 2, sampling duration: 10 s", "runs": ["c12"]},
        ],
        "runs": {
            "d0": run("Depth 0 (single expert)", 0, (4.634, (None, 0.0, 0), (None, 0.0, 0), 900),
                      (4.32, (None, 0.0, 0), (None, 0.0, 0), 60)),
            "d1": run("Depth 1", 1, (2.861, (2.75, 0.962, 866), (0.7071, 0.449, 404), 900),
                      (4.27, (4.18, 0.955, 57), (0.28, 0.5, 30), 60)),
            "c12": run("12 m", 12.0, (1.0, (0.9, 1.0, 300), (0.5, 0.5, 150), 300),
                       (0.0, (None, 0.0, 0), (None, 0.0, 0), 0), parameter="crop_size_m"),
        },
        "timing": {"frame_features": [{"points": 524, "seconds_median": 0.0021},
                                      {"points": 2093, "seconds_median": 0.0105}],
                   "inference": {"seconds_per_sample_single": 0.0012, "seconds_per_sample_batch": 0.00002},
                   "session_features": {"seconds": 95.0, "frames": 27000, "crop_size_m": 10.0},
                   "simulate_s": 300.0, "total_s": 900.0},
    }


def test_number_formats_follow_table_one():
    assert fmt_rmse(4.634) == "4.63"
    assert fmt_rmse(0.7071) == "0.707"
    assert fmt_rmse(0.2649) == "0.265"
    assert fmt_rmse(12.34) == "12.3"
    assert fmt_rmse(None) == "–"
    assert fmt_cell(2.53, 0.931) == "2.53 (93.1 %)"
    assert fmt_cell(3.53, 1.0) == "3.53 (100 %)"
    assert fmt_cell(None, 0.0) == "– (0 %)"


def test_table_layout_matches_table_one():
    md = render_table_md(results())
    lines = md.splitlines()
    i = lines.index("## Tree depth experiments | All data, sampling duration: 10 s, crop box: 10 m")
    assert lines[i + 2] == "| Metric | Split | Depth 0 (single expert) | Depth 1 |"
    assert lines[i + 3] == "|---|---|---|---|"
    assert lines[i + 4] == "| RMSE [mm/h] | Train | 4.63 | 2.86 |"
    assert lines[i + 5] == "|  | Val. | 4.32 | 4.27 |"
    assert lines[i + 6] == "| < 25 % error prob. | Train | – (0 %) | 2.75 (96.2 %) |"
    assert lines[i + 7] == "|  | Val. | – (0 %) | 4.18 (95.5 %) |"
    assert lines[i + 8] == "| < 10 % error prob. | Train | – (0 %) | 0.707 (44.9 %) |"
    assert lines[i + 9] == "|  | Val. | – (0 %) | 0.280 (50.0 %) |"
    assert lines[i + 10] == "| Samples | train/val | 900/60 | 900/60 |"
    # The paper's numbers for the same configurations follow the block.
    j = lines.index("Paper (real data, Table I):", i)
    assert lines[j + 4] == "| RMSE [mm/h] | Train | 4.63 | 2.86 |"
    assert lines[j + 6] == "| < 25 % error prob. | Train | – (0 %) | 2.75 (96.2 %) |"
    # A crop box the paper did not test has no paper block; an empty validation split shows "–".
    k = lines.index("## Crop box experiments | Stationary data only, tree depth: 2, sampling duration: 10 s")
    assert lines[k + 5] == "|  | Val. | – |"
    assert lines[k + 7] == "|  | Val. | – |"
    assert "Paper (real data" not in "\n".join(lines[k:lines.index("## Timing")])
    # Timing table: ours next to the paper's.
    assert "| Per-frame features, 524 points | 2.1 ms | 35 ms |" in lines
    assert "| Per-frame features, 2093 points | 10.5 ms | 430 ms |" in lines
    assert "| Inference per sample (one at a time) | 1.2 ms | 7.3 ms |" in lines
    assert "| Whole-session features (10 m box, 27000 frames) | 95.0 s | – |" in lines
    assert "| Whole experiment | 15.0 min | – |" in lines


def test_paper_cells_lookup():
    assert paper_cells("duration_s", 15)["0.25"]["train"] == [2.42, 0.955]
    assert paper_cells("depth", 2)["rmse"] == {"train": 3.33, "val": 3.53}
    assert paper_cells("crop_size_m", 12.0) is None
    assert paper_cells("depth", 3, secondary=True)["0.25"]["train"] == [2.02, 0.885]


def test_write_results_is_strict_json(tmp_path):
    r = results()
    write_results(r, tmp_path)
    back = json.loads((tmp_path / "results.json").read_text())
    assert back["runs"]["d1"]["metrics"]["train"]["cutoffs"]["0.25"]["rmse"] == 2.75
    assert (tmp_path / "table.md").read_text() == render_table_md(r)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_findings_are_computed_from_the_numbers():
    from rainfall_core.experiments.report import findings

    r = results()
    r["runs"]["d1"]["calibration"] = {"train": {"ece": 0.04, "mean_error_prob": 0.2, "observed_outside": 0.22}}
    r["runs"]["d0"]["calibration"] = {"train": {"ece": 0.3, "mean_error_prob": 0.8, "observed_outside": 0.5}}
    r["baseline"] = "d1"
    f = {x["finding"].split(" (")[0]: x for x in findings(r)}
    depth = f["tree depth >= 1 beats a single expert"]
    # Each finding says on which split and against which target it holds: here train yes, val. yes
    # (4.27 < 4.32), and no truth to speak of.
    assert depth["holds"] == {"train/target": True, "val/target": True, "train/truth": None, "val/truth": None}
    assert "Depth 0 (single expert): 4.63 (4.32); Depth 1: 2.86 (4.27)" == depth["evidence"]
    drop = next(x for x in findings(r) if x["finding"].startswith("dropping"))
    # d0 keeps nothing below 25 %, d1 and c12 lower the RMSE while keeping most samples
    assert drop["holds"]["train/target"] is False and drop["evidence"].startswith("train/target: 2 of 3")
    cal = next(x for x in findings(r) if "calibrated" in x["finding"])
    assert cal["holds"]["train/target"] is False and cal["holds"]["val/target"] is None
    assert "d1: mean predicted 0.20, observed outside 0.22, error 0.04" in cal["evidence"]
    r["runs"]["d1"]["metrics"]["train"]["rmse"] = 5.0
    assert next(x for x in findings(r) if x["finding"].startswith("tree depth"))["holds"]["train/target"] is False
    assert "## Findings to check" in render_table_md(r)


def test_findings_and_table_against_the_truth():
    from rainfall_core.experiments.report import findings

    r = results()
    for rid, (tr, va) in {"d0": (1.5, 0.7), "d1": (2.6, 2.9)}.items():
        r["runs"][rid]["truth"] = {"train": {"n": 900, "rmse": tr, "cutoffs": {}},
                                   "val": {"n": 60, "rmse": va, "cutoffs": {}}}
        r["runs"][rid]["reference"] = {"train": {"source": "truth", "floor_rmse": 3.0, "excess_rmse": 1.0},
                                       "val": {"source": "truth", "floor_rmse": 3.1, "excess_rmse": 1.0}}
    depth = next(x for x in findings(r) if x["finding"].startswith("tree depth"))
    # Against the target depth 1 wins; against the truth the single expert does, on both splits.
    assert depth["holds"] == {"train/target": True, "val/target": True, "train/truth": False, "val/truth": False}
    floor = next(x for x in findings(r) if "target's own error" in x["finding"])
    assert floor["holds"] == {"train/target": False, "val/target": True}
    md = render_table_md(r).splitlines()
    i = md.index("## Tree depth experiments | All data, sampling duration: 10 s, crop box: 10 m")
    assert md[i + 6] == "| RMSE vs truth [mm/h] | Train | 1.50 | 2.60 |"
    assert md[i + 8] == "| Target vs truth (floor) | Train | 3.00 | 3.00 |"


def test_comparison_cells_put_ours_next_to_the_paper():
    from rainfall_core.experiments.report import render_comparison_md

    md = render_comparison_md(results()).splitlines()
    assert "| RMSE train | 4.63 / 4.63 | 2.86 / 2.86 |" in md
    assert "| < 25 % train | – (0 %) / – (0 %) | 2.75 (96.2 %) / 2.75 (96.2 %) |" in md
    assert "| RMSE val. | – / – |" in md  # crop 12 m: empty validation split, not in the paper


def test_outputs_get_the_usual_file_mode(tmp_path):
    import os

    write_results(results(), tmp_path)
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "table.md").stat().st_mode & 0o777 == 0o666 & ~umask
