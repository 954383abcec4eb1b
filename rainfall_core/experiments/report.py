"""Experiment reports: ``results.json`` (every number of every configuration) and ``table.md``.

``table.md`` is laid out as the paper's Table I: one block per sweep, headed by the sweep's
static parameters; one column per value; rows RMSE (train, val) and, for each error-probability
cutoff, the RMSE of the predictions below it with the share of samples kept in brackets. A
timing table follows, and, where the paper has the same configuration, the paper's numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rainfall_core.fileio import atomic_write_text

RESULTS_FORMAT = "lidar-rainfall-experiment"
RESULTS_VERSION = 1

# Table I and Sec. V of the paper (real data from the NIED facility), for comparison only.
# Cells: [rmse, retention] (retention None where the paper gives only an RMSE); None = "-".
_D = "depth"
PAPER_TABLE: dict[str, Any] = {
    "source": "Karlsson et al., Probabilistic Rainfall Estimation from Automotive Lidar, Table I / Fig. 7",
    "sweeps": {
        "depth": {
            0: {"rmse": {"train": 4.63, "val": 4.32}, "0.25": {"train": [None, 0.0], "val": [None, 0.0]},
                "0.1": {"train": [None, 0.0], "val": [None, 0.0]}},
            1: {"rmse": {"train": 2.86, "val": 4.27}, "0.25": {"train": [2.75, 0.962], "val": [4.18, 0.955]},
                "0.1": {"train": [0.707, 0.449], "val": [0.28, 0.50]}},
            2: {"rmse": {"train": 3.33, "val": 3.53}, "0.25": {"train": [2.53, 0.931], "val": [3.53, 1.0]},
                "0.1": {"train": [0.872, 0.50], "val": [0.265, 0.50]}},
            3: {"rmse": {"train": 2.91, "val": 3.57}, "0.25": {"train": [2.45, 0.917], "val": [3.57, 1.0]},
                "0.1": {"train": [1.24, 0.453], "val": [0.911, 0.409]}},
            4: {"rmse": {"train": 4.01, "val": 6.41}, "0.25": {"train": [2.10, 0.661], "val": [5.80, 0.864]},
                "0.1": {"train": [1.63, 0.514], "val": [4.18, 0.545]}},
        },
        "duration_s": {
            5.0: {"rmse": {"train": 4.41, "val": 3.07}, "0.25": {"train": [3.05, 0.812], "val": [2.58, 0.86]},
                  "0.1": {"train": [1.18, 0.475], "val": [0.346, 0.453]}},
            10.0: {"rmse": {"train": 3.33, "val": 3.53}, "0.25": {"train": [2.53, 0.931], "val": [3.53, 1.0]},
                   "0.1": {"train": [0.872, 0.50], "val": [0.265, 0.50]}},
            15.0: {"rmse": {"train": 2.89, "val": 3.60}, "0.25": {"train": [2.42, 0.955], "val": [3.60, 1.0]},
                   "0.1": {"train": [0.656, 0.50], "val": [0.265, 0.50]}},
        },
        "crop_size_m": {
            10.0: {"rmse": {"train": 2.55, "val": 4.24}, "0.25": {"train": [2.37, 0.964], "val": [2.37, 1.0]},
                   "0.1": {"train": [0.600, 0.50], "val": [0.224, 0.50]}},
            15.0: {"rmse": {"train": 2.35, "val": 5.54}, "0.25": {"train": [2.12, 0.979], "val": [5.54, 1.0]},
                   "0.1": {"train": [1.78, 0.847], "val": [5.54, 1.0]}},
            20.0: {"rmse": {"train": 1.91, "val": 6.13}, "0.25": {"train": [1.88, 0.992], "val": [6.12, 1.0]},
                   "0.1": {"train": [1.85, 0.877], "val": [6.12, 1.0]}},
        },
    },
    # Fig. 7: secondary set (VLP-32C, depth 3, 10 s, 10 m); the paper gives no RMSE of all samples.
    "secondary": {"0.25": {"train": [2.02, 0.885]}, "0.1": {"train": [1.92, 0.744]}},
    "timing": {"frame_features_s": {"524": 0.035, "2093": 0.43}, "inference_s": 0.0073},
}


def paper_cells(parameter: str, value: Any, *, secondary: bool = False) -> dict[str, Any] | None:
    """The paper's Table I cells for one configuration, or None if the paper has none."""
    if secondary:
        return PAPER_TABLE["secondary"]
    table = PAPER_TABLE["sweeps"].get(parameter)
    if table is None:
        return None
    for k, v in table.items():
        if math.isclose(float(k), float(value)):
            return v
    return None


def write_results(results: dict[str, Any], out_dir: Path) -> None:
    """Write ``results.json`` and ``table.md`` into ``out_dir`` (atomically)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "results.json", json.dumps(_json_keys(results), indent=1, allow_nan=False) + "\n")
    atomic_write_text(out_dir / "table.md", render_table_md(results))


def _json_keys(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_keys(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_keys(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------------- formatting

def fmt_rmse(v: float | None) -> str:
    """Three significant digits as in Table I (4.63, 0.707); "–" when there is nothing to show."""
    if v is None:
        return "–"
    if v == 0:
        return "0"
    digits = max(0, 2 - int(math.floor(math.log10(abs(v)))))
    return f"{v:.{digits}f}"


def fmt_retention(r: float | None) -> str:
    if r is None:
        return "–"
    pct = 100 * r
    return "100 %" if pct >= 99.95 else f"{pct:.1f} %"


def fmt_cell(rmse: float | None, retention: float | None) -> str:
    """``2.53 (93.1 %)``; ``– (0 %)`` when no prediction is below the cutoff."""
    if retention is not None and retention == 0:
        return "– (0 %)"
    return f"{fmt_rmse(rmse)} ({fmt_retention(retention)})"


def table_rows(results: dict[str, Any], run_ids: list[str]) -> list[tuple[str, str, list[str]]]:
    """(metric, split, cells) rows of one Table I block for ``run_ids``: RMSE against the target,
    below each cutoff; with truth, the RMSE against the true rate and the target's own error."""
    rows: list[tuple[str, str, list[str]]] = []
    splits = (("train", "Train"), ("val", "Val."))
    for i, (split, name) in enumerate(splits):
        cells = [fmt_rmse(m["rmse"]) if m["n"] else "–"
                 for m in (results["runs"][r]["metrics"][split] for r in run_ids)]
        rows.append(("RMSE [mm/h]" if i == 0 else "", name, cells))
    rows += _truth_rows(results, run_ids)
    for c in results["cutoffs"]:
        key = f"{c:g}"
        for i, (split, name) in enumerate(splits):
            cells = []
            for r in run_ids:
                m = results["runs"][r]["metrics"][split]
                cell = m["cutoffs"][key]
                cells.append("–" if not m["n"] else fmt_cell(cell["rmse"], cell["retention"]))
            rows.append((f"< {100 * c:g} % error prob." if i == 0 else "", name, cells))
    return rows


def _truth_rows(results: dict[str, Any], run_ids: list[str]) -> list[tuple[str, str, list[str]]]:
    if not any(results["runs"][r].get("truth") for r in run_ids):
        return []
    rows: list[tuple[str, str, list[str]]] = []
    for i, (split, name) in enumerate((("train", "Train"), ("val", "Val."))):
        rows.append(("RMSE vs truth [mm/h]" if i == 0 else "", name,
                     [fmt_rmse(_rmse(results, r, split, "truth")) for r in run_ids]))
    for i, (split, name) in enumerate((("train", "Train"), ("val", "Val."))):
        cells = []
        for r in run_ids:
            ref = (results["runs"][r].get("reference") or {}).get(split) or {}
            cells.append(fmt_rmse(ref.get("floor_rmse")))
        rows.append(("Target vs truth (floor)" if i == 0 else "", name, cells))
    return rows


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return lines


def render_table_md(results: dict[str, Any]) -> str:
    """Markdown of Table I for ``results`` (ours), the paper's where it has the configuration,
    and the timing table."""
    lines = [f"# {results['title']}", ""]
    sess = results["session"]
    origin = (f"simulated session `{Path(sess['dir']).name}` (preset {Path(sess['preset']).name}, seed {sess['seed']})"
              if sess.get("simulated") else f"session `{sess['dir']}`")
    lines += [f"Data: {origin}, sensor {sess.get('sensor', '?')}. RMSE in mm/h; in brackets the share of "
              "samples kept below the error-probability cutoff.", ""]
    reference = results.get("paper_reference", "table1")
    for sweep in results["sweeps"]:
        runs = sweep["runs"]
        labels = [results["runs"][r]["label"] for r in runs]
        lines += [f"## {sweep['title']} | {sweep['static']}", ""]
        body = [[m, s, *cells] for m, s, cells in table_rows(results, runs)]
        lines += _md_table(["Metric", "Split", *labels], body)
        n = [f"{results['runs'][r]['n_train']}/{results['runs'][r]['n_val']}" for r in runs]
        lines += [f"| Samples | train/val | {' | '.join(n)} |", ""]
        paper = ([] if reference == "none" else
                 [paper_cells(sweep["parameter"], results["runs"][r]["value"], secondary=reference == "secondary")
                  for r in runs])
        if any(p is not None for p in paper):
            which = "Fig. 7, secondary set" if reference == "secondary" else "Table I"
            lines += [f"Paper (real data, {which}):", ""]
            lines += _md_table(["Metric", "Split", *labels], _paper_rows(paper, results["cutoffs"]))
            lines.append("")
    found = findings(results)
    if found:
        lines += ["## Findings to check", "",
                  "Computed from the numbers above, on each split and against the target (the disdrometer) and "
                  "the truth (the true rate in the lidar's volume, simulated sessions only). Evidence: training "
                  "split, validation in brackets.", ""]
        lines += _md_table(["Finding", "train / target", "val. / target", "train / truth", "val. / truth", "Evidence"],
                           [[f["finding"], *holds_cells(f), f["evidence"]] for f in found])
        lines.append("")
    lines += ["## Timing", ""]
    lines += _md_table(["Measurement", "Ours", "Paper"], [list(r) for r in timing_rows(results)])
    lines.append("")
    return "\n".join(lines)


def _paper_rows(paper: list[dict | None], cutoffs: list[float]) -> list[list[str]]:
    rows = []
    for i, (split, name) in enumerate((("train", "Train"), ("val", "Val."))):
        rows.append(["RMSE [mm/h]" if i == 0 else "", name,
                     *[fmt_rmse(p["rmse"][split]) if p and "rmse" in p and split in p["rmse"] else "–" for p in paper]])
    for c in cutoffs:
        key = f"{c:g}"
        for i, (split, name) in enumerate((("train", "Train"), ("val", "Val."))):
            cells = []
            for p in paper:
                cell = p.get(key, {}).get(split) if p else None
                cells.append(fmt_cell(cell[0], cell[1]) if cell else "–")
            rows.append([f"< {100 * c:g} % error prob." if i == 0 else "", name, *cells])
    return rows


def timing_rows(results: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(measurement, ours, paper) rows of the timing table."""
    t = results["timing"]
    paper = PAPER_TABLE["timing"]
    rows = []
    for ff in t.get("frame_features", []):
        ref = paper["frame_features_s"].get(str(ff["points"]))
        rows.append((f"Per-frame features, {ff['points']} points", _ms(ff["seconds_median"]),
                     _ms(ref) if ref is not None else "–"))
    inf = t.get("inference", {})
    if "seconds_per_sample_single" in inf:
        rows.append(("Inference per sample (one at a time)", _ms(inf["seconds_per_sample_single"]),
                     _ms(paper["inference_s"])))
        rows.append(("Inference per sample (batch)", _ms(inf["seconds_per_sample_batch"]), "–"))
    sf = t.get("session_features", {})
    if sf:
        frames = f", {sf['frames']} frames" if sf.get("frames") else ""
        note = " (from the frame cache)" if sf.get("cached") else ""
        rows.append((f"Whole-session features ({sf['crop_size_m']:g} m box{frames})",
                     f"{sf['seconds']:.1f} s{note}", "–"))
    if t.get("frame_tables_wall_s") is not None:
        n = len(t.get("frame_tables", []))
        rows.append((f"All frame tables of the experiment ({n} recording x crop box, parallel)",
                     f"{t['frame_tables_wall_s']:.0f} s", "–"))
    if t.get("simulate_s"):
        rows.append(("Simulating the session", f"{t['simulate_s']:.0f} s", "–"))
    trains = [r["timing"]["train_s"] for r in results["runs"].values() if r.get("same_as") is None]
    if trains:
        rows.append((f"Training ({len(trains)} models)", f"{sum(trains):.1f} s total, max {max(trains):.1f} s", "–"))
    if "total_s" in t:
        rows.append(("Whole experiment", f"{t['total_s'] / 60:.1f} min", "–"))
    return rows


def _ms(seconds: float) -> str:
    return f"{1000 * seconds:.3g} ms"


# ------------------------------------------------------------------------------------ findings

# "Roughly calibrated": the bin-weighted mean |observed - predicted| miss rate is at most this.
CALIBRATION_TOLERANCE = 0.10


def _sweep_by_parameter(results: dict[str, Any], parameter: str) -> dict[str, Any] | None:
    for s in results["sweeps"]:
        if s["parameter"] == parameter and len(s["runs"]) > 1:
            return s
    return None


def _rmse(results: dict[str, Any], rid: str, split: str = "train", against: str = "target") -> float | None:
    """RMSE of a run on ``split`` against the target (the disdrometer) or the ``truth`` (the true
    rate, when the session knows it); None when the split is empty or has no truth."""
    run = results["runs"][rid]
    m = run["metrics"][split] if against == "target" else (run.get("truth") or {}).get(split)
    return m["rmse"] if m and m["n"] else None


def _cell_of(results: dict[str, Any], rid: str, split: str, against: str, cut: str) -> dict[str, Any] | None:
    run = results["runs"][rid]
    m = run["metrics"][split] if against == "target" else (run.get("truth") or {}).get(split)
    return m["cutoffs"].get(cut) if m and m["n"] else None


#: The (split, target) combinations every finding is evaluated on, in table order.
VIEWS = (("train", "target"), ("val", "target"), ("train", "truth"), ("val", "truth"))


def view_key(split: str, against: str) -> str:
    return f"{split}/{against}"


def has_truth(results: dict[str, Any]) -> bool:
    return any(run.get("truth") for run in results["runs"].values())


def _series(results: dict[str, Any], sweep: dict[str, Any], against: str = "target") -> str:
    parts = []
    for rid in sweep["runs"]:
        run = results["runs"][rid]
        val = _rmse(results, rid, "val", against)
        parts.append(f"{run['label']}: {fmt_rmse(_rmse(results, rid, 'train', against))}"
                     + (f" ({fmt_rmse(val)})" if val is not None else ""))
    return "; ".join(parts)


# "Lowers" needs a decrease by more than this share of the value: differences below it are noise.
MIN_DECREASE_REL = 0.01


def _decreasing(values: list[float | None]) -> bool | None:
    known = [v for v in values if v is not None]
    if len(known) != len(values) or not known:
        return None
    return all(b < a * (1 - MIN_DECREASE_REL) for a, b in zip(known, known[1:]))


def findings(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The findings to check, evaluated on these results (nothing is tuned to them), on every
    split and against every target the results have.

    Returns:
        one dict per finding: ``finding``, ``holds`` (``{"train/target": True | False | None, ...}``
        for :data:`VIEWS`, None where undecidable or without truth) and ``evidence`` (the numbers:
        training split first, validation in brackets; ``truth:`` the same against the true rate).
    """
    out: list[dict[str, Any]] = []
    truth = has_truth(results)

    def evidence(sweep: dict[str, Any]) -> str:
        text = _series(results, sweep)
        return text + (f"; truth: {_series(results, sweep, 'truth')}" if truth else "")

    depth = _sweep_by_parameter(results, "depth")
    if depth is not None:
        runs = {results["runs"][r]["value"]: r for r in depth["runs"]}
        if 0 in runs and len(runs) > 1:
            holds = {}
            for split, against in VIEWS:
                base = _rmse(results, runs[0], split, against)
                deeper = [_rmse(results, r, split, against) for d, r in runs.items() if d >= 1]
                known = [v for v in deeper if v is not None]
                holds[view_key(split, against)] = (None if base is None or len(known) != len(deeper) else
                                                   all(v < base * (1 - MIN_DECREASE_REL) for v in known))
            out.append({"finding": "tree depth >= 1 beats a single expert (RMSE)", "holds": holds,
                        "evidence": evidence(depth)})
    cut = f"{results['cutoffs'][0]:g}"
    holds, notes = {}, []
    for split, against in VIEWS:
        kept, lowered, total = [], 0, 0
        for rid, run in results["runs"].items():
            if run.get("same_as"):
                continue
            rmse, cell = _rmse(results, rid, split, against), _cell_of(results, rid, split, against, cut)
            if rmse is None or cell is None:
                continue
            total += 1
            if cell["rmse"] is not None and cell["rmse"] < rmse * (1 - MIN_DECREASE_REL) and cell["retention"] >= 0.5:
                lowered += 1
            kept.append(cell["retention"])
        holds[view_key(split, against)] = (lowered == total) if total else None
        if total:
            notes.append(f"{split}/{against}: {lowered} of {total}, kept {100 * min(kept):.1f}-{100 * max(kept):.1f} %")
    if notes:
        out.append({"finding": f"dropping predictions above {100 * float(cut):g} % error probability lowers RMSE "
                               "while keeping most (>= 50 %) samples",
                    "holds": holds, "evidence": "; ".join(notes)})
    for parameter, text in (("duration_s", "longer sampling duration lowers RMSE"),
                            ("crop_size_m", "a larger crop box lowers RMSE (stationary data)")):
        sweep = _sweep_by_parameter(results, parameter)
        if sweep is not None:
            order = sorted(sweep["runs"], key=lambda r: results["runs"][r]["value"])
            out.append({"finding": text,
                        "holds": {view_key(sp, ag): _decreasing([_rmse(results, r, sp, ag) for r in order])
                                  for sp, ag in VIEWS},
                        "evidence": evidence({**sweep, "runs": order})})
    out += _calibration_findings(results)
    floors = _floor_finding(results)
    if floors is not None:
        out.append(floors)
    return out


def _calibration_findings(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Calibration of the error probability (ECE) and of the whole predictive distribution (50 % /
    90 % central interval coverage), on each split, against the target (what the model predicts)."""
    out = []
    base = results.get("baseline")
    eces: dict[str, dict[str, float]] = {}
    covs: dict[str, dict[str, tuple[float, float]]] = {}
    for split in ("train", "val"):
        eces[split], covs[split] = {}, {}
        for rid, run in results["runs"].items():
            if run.get("same_as"):
                continue
            cal = run.get("calibration", {}).get(split, {})
            if cal.get("ece") is not None:
                eces[split][rid] = cal["ece"]
            cov = cal.get("coverage", {})
            if cov.get("observed"):
                nominal = [round(v, 6) for v in cov["nominal"]]
                if 0.5 in nominal and 0.9 in nominal:
                    covs[split][rid] = (cov["observed"][nominal.index(0.5)], cov["observed"][nominal.index(0.9)])
    if any(eces.values()):
        notes = []
        for split, e in eces.items():
            if not e:
                continue
            ref = base if base in e else max(e, key=lambda rid: e[rid])
            cal = results["runs"][ref]["calibration"][split]
            notes.append(f"{split}: {ref}: mean predicted {cal['mean_error_prob']:.2f}, observed outside "
                         f"{cal['observed_outside']:.2f}, error {e[ref]:.2f}; all runs {min(e.values()):.2f}-"
                         f"{max(e.values()):.2f}")
        out.append({"finding": "the error probability is roughly calibrated (bin-weighted |observed - predicted| "
                               f"<= {CALIBRATION_TOLERANCE:g})",
                    "holds": {view_key(sp, "target"): (all(v <= CALIBRATION_TOLERANCE for v in eces[sp].values())
                                                       if eces[sp] else None) for sp in ("train", "val")},
                    "evidence": "; ".join(notes)})
    if any(covs.values()):
        notes, holds = [], {}
        for split, c in covs.items():
            if not c:
                continue
            ref = base if base in c else next(iter(c))
            off = {rid: max(abs(c50 - 0.5), abs(c90 - 0.9)) for rid, (c50, c90) in c.items()}
            holds[view_key(split, "target")] = all(v <= CALIBRATION_TOLERANCE for v in off.values())
            notes.append(f"{split}: {ref}: 50 % interval covers {c[ref][0]:.2f}, 90 % covers {c[ref][1]:.2f}; "
                         f"largest deviation over runs {max(off.values()):.2f}")
        out.append({"finding": "the whole predictive distribution is calibrated (central 50 % / 90 % intervals "
                               f"cover within {CALIBRATION_TOLERANCE:g} of nominal)", "holds": holds,
                    "evidence": "; ".join(notes)})
    return out


def _floor_finding(results: dict[str, Any]) -> dict[str, Any] | None:
    """Whether training RMSEs sit above the target's own error (RMS(target - truth)): below it, a
    model fits the noise of its reference."""
    rows = []
    holds: dict[str, bool | None] = {}
    for split in ("train", "val"):
        above, total = 0, 0
        for rid, run in results["runs"].items():
            ref = (run.get("reference") or {}).get(split)
            m = run["metrics"][split]
            if run.get("same_as") or not ref or ref.get("floor_rmse") is None or not m["n"]:
                continue
            total += 1
            above += m["rmse"] >= ref["floor_rmse"]
            rows.append((split, rid, m["rmse"], ref["floor_rmse"]))
        holds[view_key(split, "target")] = (above == total) if total else None
    if not rows:
        return None
    parts = []
    for split in ("train", "val"):
        sel = [r for r in rows if r[0] == split]
        if sel:
            parts.append(f"{split}: RMSE {min(r[2] for r in sel):.2f}-{max(r[2] for r in sel):.2f} vs floor "
                         f"{min(r[3] for r in sel):.2f}-{max(r[3] for r in sel):.2f}")
    return {"finding": "the models stay above the target's own error (RMSE >= RMS(target - truth)): they do not fit "
                       "the reference's noise", "holds": holds, "evidence": "; ".join(parts)}


def holds_cells(finding: dict[str, Any]) -> list[str]:
    """The finding's verdict per :data:`VIEWS` as table cells (yes / no / n/a)."""
    h = finding["holds"]
    return [{True: "yes", False: "no", None: "n/a"}[h.get(view_key(sp, ag))] for sp, ag in VIEWS]


def render_comparison_md(results: dict[str, Any]) -> str:
    """Compact side-by-side markdown: per sweep, each cell ``ours / paper`` (README use)."""
    reference = results.get("paper_reference", "table1")
    lines: list[str] = []
    for sweep in results["sweeps"]:
        runs = sweep["runs"]
        labels = [results["runs"][r]["label"] for r in runs]
        paper = [None if reference == "none" else
                 paper_cells(sweep["parameter"], results["runs"][r]["value"], secondary=reference == "secondary")
                 for r in runs]
        lines += [f"**{sweep['title']}** ({sweep['static']}), ours / paper:", ""]
        rows = []
        for split, name in (("train", "RMSE train"), ("val", "RMSE val.")):
            cells = []
            for r, p in zip(runs, paper):
                m = results["runs"][r]["metrics"][split]
                ours = fmt_rmse(m["rmse"]) if m["n"] else "–"
                theirs = fmt_rmse(p["rmse"][split]) if p and "rmse" in p and split in p["rmse"] else "–"
                cells.append(f"{ours} / {theirs}")
            rows.append([name, *cells])
        if any(results["runs"][r].get("truth") for r in runs):
            for split, name in (("train", "RMSE train vs truth"), ("val", "RMSE val. vs truth")):
                rows.append([name, *[fmt_rmse(_rmse(results, r, split, "truth")) for r in runs]])
            for split, name in (("train", "floor train (target vs truth)"), ("val", "floor val.")):
                rows.append([name, *[fmt_rmse(((results["runs"][r].get("reference") or {}).get(split) or {})
                                              .get("floor_rmse")) for r in runs]])
        for c in results["cutoffs"]:
            key = f"{c:g}"
            cells = []
            for r, p in zip(runs, paper):
                cell = results["runs"][r]["metrics"]["train"]["cutoffs"][key]
                ref = p.get(key, {}).get("train") if p else None
                ours = fmt_cell(cell['rmse'], cell['retention'])
                cells.append(f"{ours} / {fmt_cell(ref[0], ref[1]) if ref else '–'}")
            rows.append([f"< {100 * c:g} % train", *cells])
        lines += _md_table(["", *labels], rows)
        lines.append("")
    return "\n".join(lines)
