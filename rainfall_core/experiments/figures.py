"""Experiment figures as self-contained plotly HTML (plotly.js inline; nothing from the internet).

Built from ``results.json`` alone, so they can be re-made without re-running anything:

- ``fig5_depth.html``: prediction vs target per tree depth (the paper's Fig. 5);
- ``fig6_duration_crop_filter.html``: rows per sampling duration, per crop box and the
  uncertainty filter on the baseline run (all, < 25 %, < 10 %) (Fig. 6);
- ``sweep_<name>.html``: any other sweep, one panel per value;
- ``baseline.html``: the baseline run alone (Fig. 1; Fig. 7 for the secondary set);
- ``retention.html``: RMSE vs retention as the error-probability cutoff varies;
- ``calibration.html``: predicted error probability vs observed fraction of targets outside
  the window;
- ``timing.html``: the timing table.

Points are coloured by error probability; dotted lines are the +-max(5 %, 2.5 mm/h) bounds
around the target; validation samples are outlined in red. PNG copies are made by screenshotting
the HTML with headless chromium when it is installed (``png=True``); nothing else can render
plotly offline here (kaleido is not installed).
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.fileio import atomic_write_text

BOUND_REL = 0.05
BOUND_FLOOR_MMH = 2.5
COLORSCALE = "Viridis"
#: Marker of each cutoff in the retention figure (cycled when there are more cutoffs).
CUTOFF_SYMBOLS = ("circle", "diamond", "square", "triangle-up", "cross")
CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "chromium", "chromium-browser", "google-chrome")


def bounds(target_mmh: np.ndarray) -> np.ndarray:
    """Half-width of the error bounds drawn around the target: max(5 %, 2.5 mm/h)."""
    return np.maximum(BOUND_REL * np.asarray(target_mmh, float), BOUND_FLOOR_MMH)


# ------------------------------------------------------------------------------ scatter panels

def _panel_data(run: dict[str, Any], cutoff: float | None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    out = {}
    for split in ("train", "val"):
        s = run["samples"][split]
        y, p, e = (np.asarray([np.nan if v is None else v for v in s[k]], float) for k in ("y", "pred", "err"))
        keep = np.isfinite(p) & np.isfinite(e)
        if cutoff is not None:
            keep &= e < cutoff
        out[split] = (y[keep], p[keep], e[keep])
    return out


def _panel_title(run: dict[str, Any], cutoff: float | None, cutoffs: list[float]) -> str:
    from rainfall_core.experiments.report import fmt_cell, fmt_rmse

    m = run["metrics"]["train"]
    if cutoff is None:
        first = f"{cutoffs[0]:g}"
        cell = m["cutoffs"][first]
        truth = ""
        t = (run.get("truth") or {})
        if t.get("train") and t["train"]["n"]:
            val = t.get("val") or {}
            truth = (f"<br>vs truth: train {fmt_rmse(t['train']['rmse'])}"
                     + (f", val. {fmt_rmse(val['rmse'])}" if val.get("n") else "") + " mm/h")
        return (f"{run['label']}<br><sup>RMSE {fmt_rmse(m['rmse'])} mm/h; "
                f"&lt;{100 * cutoffs[0]:g} %: {fmt_cell(cell['rmse'], cell['retention'])}{truth}</sup>")
    cell = m["cutoffs"][f"{cutoff:g}"]
    return (f"{run['label']}, error prob. &lt; {100 * cutoff:g} %<br>"
            f"<sup>RMSE {fmt_cell(cell['rmse'], cell['retention'])}</sup>")


def scatter_grid(results: dict[str, Any], rows: list[list[tuple[str, float | None]]], *,
                 row_titles: list[str] | None = None, title: str = ""):
    """A grid of prediction-vs-target panels.

    Args:
        rows: per row, the panels as (run_id, cutoff or None for all samples).
        row_titles: a heading per row (shown at the left).
    Returns:
        a plotly Figure.
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    n_rows = len(rows)
    n_cols = max(len(r) for r in rows)
    titles = []
    for r in rows:
        for rid, cut in r:
            titles.append(_panel_title(results["runs"][rid], cut, results["cutoffs"]))
        titles += [""] * (n_cols - len(r))
    fig = make_subplots(rows=n_rows, cols=n_cols, subplot_titles=titles, row_titles=row_titles,
                        horizontal_spacing=0.06 if n_cols > 1 else 0.1,
                        vertical_spacing=min(0.14, 0.5 / max(1, n_rows - 1)) if n_rows > 1 else 0.1)
    hi = 1.0
    for r in rows:
        for rid, _ in r:
            for split in ("train", "val"):
                s = results["runs"][rid]["samples"][split]
                vals = [v for k in ("y", "pred") for v in s[k] if v is not None]
                if vals:
                    hi = max(hi, max(vals))
    hi *= 1.05
    grid = np.linspace(0, hi, 200)
    first = True
    for i, r in enumerate(rows, start=1):
        for j, (rid, cut) in enumerate(r, start=1):
            data = _panel_data(results["runs"][rid], cut)
            fig.add_trace(go.Scatter(x=grid, y=grid, mode="lines", line=dict(color="black", width=1),
                                     name="prediction = target", showlegend=first, hoverinfo="skip",
                                     legendgroup="diag"), row=i, col=j)
            for sign in (1, -1):
                fig.add_trace(go.Scatter(x=grid, y=grid + sign * bounds(grid), mode="lines",
                                         line=dict(color="black", width=1, dash="dot"),
                                         name="±max(5 %, 2.5 mm/h)", showlegend=first and sign == 1,
                                         hoverinfo="skip", legendgroup="bounds"), row=i, col=j)
            for split in ("train", "val"):
                y, p, e = data[split]
                val = split == "val"
                fig.add_trace(go.Scatter(
                    x=y, y=p, mode="markers", name="validation (red edge)" if val else "training",
                    showlegend=first, legendgroup=split,
                    marker=dict(color=e, coloraxis="coloraxis", size=7 if val else 5, opacity=0.9 if val else 0.7,
                                line=dict(color="red", width=1.5) if val else dict(width=0)),
                    customdata=e,
                    hovertemplate=f"{split}<br>target %{{x:.2f}} mm/h<br>prediction %{{y:.2f}} mm/h"
                                  "<br>error prob. %{customdata:.2f}<extra></extra>",
                ), row=i, col=j)
            fig.update_xaxes(range=[0, hi], title_text="target [mm/h]" if i == n_rows else None, row=i, col=j)
            fig.update_yaxes(range=[0, hi], title_text="prediction [mm/h]" if j == 1 else None, row=i, col=j)
            first = False
    height = max(480, 340 * n_rows + 170)
    # A third title line (the scores against the truth) needs room above the panels.
    with_truth = any((results["runs"][rid].get("truth") or {}) for r in rows for rid, _ in r)
    top, bottom = (140 if with_truth else 110), 120
    fig.update_layout(
        title=title, template="plotly_white",
        coloraxis=dict(colorscale=COLORSCALE, cmin=0, cmax=1, colorbar=dict(title="error<br>prob.")),
        width=max(680, 330 * n_cols + 120), height=height,
        # Below the x-axis titles: 65 px under the plot area, in paper units of its height.
        legend=dict(orientation="h", yanchor="top", y=-65 / (height - top - bottom), x=0),
        margin=dict(t=top, b=bottom),
    )
    return fig


# ----------------------------------------------------------------------------- other figures

def retention_figure(results: dict[str, Any]):
    """RMSE of the kept training samples vs the share kept, one panel per sweep."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    sweeps = results["sweeps"]
    fig = make_subplots(rows=1, cols=len(sweeps), subplot_titles=[s["title"] for s in sweeps],
                        horizontal_spacing=0.07)
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"]
    for j, sweep in enumerate(sweeps, start=1):
        for k, rid in enumerate(sweep["runs"]):
            run = results["runs"][rid]
            colour = palette[k % len(palette)]
            for split, dash in (("train", "solid"), ("val", "dash")):
                c = run["retention"][split]
                if not c["retention"]:
                    continue
                ret = np.asarray([np.nan if v is None else v for v in c["retention"]], float)
                rm = np.asarray([np.nan if v is None else v for v in c["rmse"]], float)
                fig.add_trace(go.Scatter(x=100 * ret, y=rm, mode="lines", line=dict(color=colour, dash=dash),
                                         name=f"{run['label']} ({split})", legendgroup=sweep["name"],
                                         legendgrouptitle_text=sweep["title"], showlegend=True), row=1, col=j)
            for cut, symbol in zip(results["cutoffs"], itertools.cycle(CUTOFF_SYMBOLS)):  # every cutoff, however many
                cell = run["metrics"]["train"]["cutoffs"][f"{cut:g}"]
                if cell["rmse"] is not None:
                    fig.add_trace(go.Scatter(x=[100 * cell["retention"]], y=[cell["rmse"]], mode="markers",
                                             marker=dict(color=colour, symbol=symbol, size=9),
                                             name=f"error prob. < {100 * cut:g} %", showlegend=False,
                                             hovertemplate=f"{run['label']}: &lt;{100 * cut:g} %% "
                                                           "kept %{x:.1f} %, RMSE %{y:.2f}<extra></extra>"),
                                  row=1, col=j)
        fig.update_xaxes(title_text="samples kept [%]", range=[0, 101], row=1, col=j)
        fig.update_yaxes(title_text="RMSE of kept samples [mm/h]" if j == 1 else None, rangemode="tozero", row=1, col=j)
    named = " and ".join(f"{100 * c:g} %" for c in results["cutoffs"])
    fig.update_layout(title="RMSE vs retention as the error-probability cutoff varies "
                            f"(solid: training, dashed: validation; markers: the {named} cutoffs)",
                      template="plotly_white", width=max(600, 460 * len(sweeps)), height=520)
    return fig


def calibration_points(calibration: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean predicted error prob., observed fraction outside the window, count) per non-empty bin."""
    bins = calibration.get("bins", [])
    pred = np.asarray([b["mean_error_prob"] for b in bins if b["count"]], float)
    obs = np.asarray([b["observed_outside"] for b in bins if b["count"]], float)
    cnt = np.asarray([b["count"] for b in bins if b["count"]], float)
    return pred, obs, cnt


def calibration_figure(results: dict[str, Any], split: str = "val"):
    """Row 1: observed fraction of targets outside the window vs predicted error probability.
    Row 2: observed vs nominal coverage of the central predictive intervals (the whole predictive
    distribution, from the PIT). One column per sweep, the validation split (held-out windows: on
    the training split a model that fits its targets' noise looks calibrated)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    sweeps = results["sweeps"]
    titles = [s["title"] for s in sweeps] + [f"{s['title']}: predictive intervals" for s in sweeps]
    fig = make_subplots(rows=2, cols=len(sweeps), subplot_titles=titles, horizontal_spacing=0.07,
                        vertical_spacing=0.16)
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"]
    for j, sweep in enumerate(sweeps, start=1):
        for row in (1, 2):
            fig.add_trace(go.Scatter(x=[0, 1], y=[0, 1], mode="lines", line=dict(color="black", dash="dot"),
                                     name="perfect calibration", showlegend=j == 1 and row == 1, hoverinfo="skip",
                                     legendgroup="diag"), row=row, col=j)
        notes = []
        for k, rid in enumerate(sweep["runs"]):
            run = results["runs"][rid]
            cal = run["calibration"][split]
            colour = palette[k % len(palette)]
            group = f"{sweep['name']}-{rid}"
            pred, obs, cnt = calibration_points(cal)
            if len(pred):
                size = 6 + 14 * np.sqrt(cnt / cnt.max())
                fig.add_trace(go.Scatter(x=pred, y=obs, mode="lines+markers", name=run["label"],
                                         legendgroup=group, legendgrouptitle_text=sweep["title"] if k == 0 else None,
                                         line=dict(color=colour), marker=dict(size=size, color=colour),
                                         customdata=cnt,
                                         hovertemplate=f"{run['label']}<br>predicted %{{x:.3f}}<br>observed %{{y:.3f}}"
                                                       "<br>%{customdata:.0f} samples<extra></extra>"), row=1, col=j)
            if cal.get("mean_error_prob") is not None:
                notes.append(f"{run['label']}: {cal['mean_error_prob']:.3f} / {cal['observed_outside']:.3f}")
            cov = cal.get("coverage", {})
            if cov.get("observed"):
                fig.add_trace(go.Scatter(x=cov["nominal"], y=cov["observed"], mode="lines+markers",
                                         name=run["label"], legendgroup=group, showlegend=not len(pred),
                                         line=dict(color=colour), marker=dict(color=colour, size=6),
                                         hovertemplate=f"{run['label']}<br>nominal %{{x:.2f}}<br>observed "
                                                       "%{y:.2f}<extra></extra>"), row=2, col=j)
        if notes:
            fig.add_annotation(text="mean predicted / observed outside:<br>" + "<br>".join(notes),
                               xref=f"x{'' if j == 1 else j} domain", yref=f"y{'' if j == 1 else j} domain",
                               # top left: a calibrated or pessimistic model leaves that corner empty
                               x=0.02, y=0.98, xanchor="left", yanchor="top", showarrow=False, align="left",
                               font=dict(size=10), bgcolor="rgba(255,255,255,0.8)")
        fig.update_xaxes(title_text="predicted error probability", range=[0, 1], row=1, col=j)
        fig.update_yaxes(title_text="observed fraction outside the window" if j == 1 else None, range=[0, 1.02],
                         row=1, col=j)
        fig.update_xaxes(title_text="nominal central-interval probability", range=[0, 1], row=2, col=j)
        fig.update_yaxes(title_text="observed coverage" if j == 1 else None, range=[0, 1.02], row=2, col=j)
    name = {"train": "training", "val": "validation"}[split]
    fig.update_layout(title=f"Calibration on the {name} split. Top: error probability (marker size: samples per "
                            "bin). Bottom: whole predictive distribution (PIT)",
                      template="plotly_white", width=max(640, 460 * len(sweeps) + 200), height=980)
    return fig


def timing_figure(results: dict[str, Any]):
    """The timing table as a plotly table."""
    import plotly.graph_objects as go

    from rainfall_core.experiments.report import timing_rows

    rows = timing_rows(results)
    fig = go.Figure(go.Table(
        header=dict(values=["Measurement", "Ours (this machine)", "Paper"], align="left",
                    fill_color="#dde4ee", font=dict(size=13)),
        cells=dict(values=[[r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows]], align="left",
                   font=dict(size=12), height=26)))
    fig.update_layout(title="Timing", width=900, height=140 + 30 * len(rows), margin=dict(t=60, b=10))
    return fig


# ----------------------------------------------------------------------------------- writing

def figure_plan(results: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """(file stem, description, builder) for every figure of ``results``."""
    sweeps = {s["name"]: s for s in results["sweeps"]}
    by_param: dict[str, dict[str, Any]] = {}
    for s in results["sweeps"]:
        by_param.setdefault(s["parameter"], s)
    used: set[str] = set()
    plan: list[tuple[str, str, Any]] = []
    depth = by_param.get("depth")
    if depth is not None and len(depth["runs"]) > 1:
        used.add(depth["name"])
        plan.append(("fig5_depth", "prediction vs target per tree depth (Fig. 5)",
                     lambda d=depth: scatter_grid(results, [[(r, None) for r in d["runs"]]],
                                                  title=f"{d['title']} | {d['static']}")))
    rows: list[list[tuple[str, float | None]]] = []
    row_titles: list[str] = []
    for param in ("duration_s", "crop_size_m"):
        s = by_param.get(param)
        if s is not None and len(s["runs"]) > 1:
            used.add(s["name"])
            rows.append([(r, None) for r in s["runs"]])
            row_titles.append(s["title"])
    base = results.get("baseline")
    if base is not None:
        rows.append([(base, None)] + [(base, c) for c in results["cutoffs"]])
        row_titles.append("Uncertainty filter")
    if rows:
        fig6 = len(rows) > 1  # duration and/or crop rows as well as the filter row
        plan.append(("fig6_duration_crop_filter" if fig6 else "uncertainty_filter",
                     "rows per sampling duration, per crop box, and the uncertainty filter (Fig. 6)" if fig6 else
                     "the uncertainty filter on the baseline run: all, and below each cutoff (Fig. 6, row 3)",
                     lambda: scatter_grid(results, rows, row_titles=row_titles,
                                          title="Sampling duration, crop box and uncertainty filter" if fig6 else
                                          "Uncertainty filter")))
    for name, s in sweeps.items():
        if name not in used:
            plan.append((f"sweep_{name}", f"prediction vs target, sweep '{name}'",
                         lambda s=s: scatter_grid(results, [[(r, None) for r in s["runs"]]],
                                                  title=f"{s['title']} | {s['static']}")))
    if base is not None:
        run = results["runs"][base]
        label = "Fig. 7" if results.get("paper_reference") == "secondary" else "Fig. 1"
        plan.append(("baseline", f"the baseline run {base} alone ({label})",
                     lambda: scatter_grid(results, [[(base, None)]],
                                          title=f"{results['title']}<br><sup>depth {run['model']['depth']}, "
                                                f"{run['dataset']['duration_s']:g} s, "
                                                f"{run['dataset']['crop_size_m']:g} m crop box</sup>")))
    plan.append(("retention", "RMSE vs retention curves", lambda: retention_figure(results)))
    plan.append(("calibration", "calibration: predicted error probability vs observed",
                 lambda: calibration_figure(results)))
    plan.append(("timing", "timing table", lambda: timing_figure(results)))
    return plan


def write_figures(results: dict[str, Any], out_dir: Path, *, png: bool = False) -> dict[str, Any]:
    """Write every figure of :func:`figure_plan` as self-contained HTML (and PNG if asked and possible).

    Returns:
        ``{"files": {stem: {"html": name, "png": name | None, "description": ...}}, "png": note}``.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    chromium = find_chromium() if png else None
    files: dict[str, Any] = {}
    for stem, description, build in figure_plan(results):
        fig = build()
        html = fig.to_html(include_plotlyjs=True, full_html=True, config={"displaylogo": False})
        path = out_dir / f"{stem}.html"
        atomic_write_text(path, html)
        entry = {"html": f"figures/{path.name}", "png": None, "description": description}
        if chromium is not None:
            png_path = out_dir / f"{stem}.png"
            if html_to_png(path, png_path, width=int(fig.layout.width or 900), height=int(fig.layout.height or 600),
                           chromium=chromium):
                entry["png"] = f"figures/{png_path.name}"
        files[stem] = entry
    if not png:
        note = "PNG not requested"
    elif chromium is None:
        note = "PNG not written: no chromium found (kaleido is not installed either)"
    else:
        note = f"PNG screenshots by {chromium} --headless"
    return {"files": files, "png": note}


def find_chromium() -> str | None:
    """Path of a chromium binary, or None."""
    for cand in CHROMIUM_CANDIDATES:
        found = shutil.which(cand)
        if found:
            return found
    return None


def html_to_png(html: Path, png: Path, *, width: int, height: int, chromium: str, timeout_s: float = 90.0) -> bool:
    """Screenshot ``html`` into ``png`` with headless chromium (offline); False if it failed."""
    with tempfile.TemporaryDirectory(prefix="rainfall-chromium-") as profile:
        tmp_png = png.with_name(f".{png.name}.tmp.png")
        cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
               f"--user-data-dir={profile}", f"--window-size={width},{height}",
               "--virtual-time-budget=15000", f"--screenshot={tmp_png}", html.resolve().as_uri()]
        try:
            subprocess.run(cmd, check=True, timeout=timeout_s, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except (subprocess.SubprocessError, OSError):
            tmp_png.unlink(missing_ok=True)
            return False
        if not tmp_png.is_file() or tmp_png.stat().st_size == 0:
            tmp_png.unlink(missing_ok=True)
            return False
        tmp_png.replace(png)
        return True
