"""Plotly figures of the viewer's live panels, built from a :class:`rainfall_core.timeline.RecordingTimeline`.

Each builder takes the timeline and the index of the current window (None before the first
complete window) and returns a ``plotly.graph_objects.Figure``; the viewer assigns it to a
``gui.add_plotly`` handle. They are plain functions so tests can check what a panel shows.
"""

from __future__ import annotations

import base64
import json
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np
import plotly.graph_objects as go

from app.estimate import KIND_NOTES, certain_mask, window_estimate
from rainfall_core.settings import CUTOFF
from rainfall_core.timeline import RecordingTimeline

_LAYOUT = dict(margin=dict(l=38, r=8, t=28, b=32), font=dict(size=10), showlegend=False,
               paper_bgcolor="rgba(0,0,0,0)", plot_bgcolor="rgba(0,0,0,0)")
_EXPERT_COLORS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                  "#bcbd22", "#17becf")


def _fig(title: str) -> go.Figure:
    return go.Figure(layout=dict(title=dict(text=title, font=dict(size=11)), **_LAYOUT))


@lru_cache(maxsize=64)
def empty_figure(title: str, note: str) -> go.Figure:
    """A panel that only says ``note`` (made once per title and note and shared by the views: do not change it)."""
    return _empty(title, note)


def _empty(title: str, note: str) -> go.Figure:
    fig = _fig(title)
    fig.add_annotation(text=note, showarrow=False, x=0.5, y=0.5, xref="paper", yref="paper")
    fig.update_xaxes(visible=False)
    fig.update_yaxes(visible=False)
    return fig


def tree_layout(depth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions of the gate tree: gates (K,2) in level order, experts (M,2) left to right,
    and the parent of every gate (K,) and expert (M,) as a gate index (-1 for the root).

    x is the in-order position (experts at 0..M-1), y the level (root at the top).
    """
    n_gates = 2 ** depth - 1
    n_experts = 2 ** depth
    gates = np.zeros((n_gates, 2))
    gate_parent = np.full(n_gates, -1)
    for k in range(n_gates):
        level = int(np.floor(np.log2(k + 1)))
        pos = k + 1 - 2 ** level
        span = n_experts / 2 ** level
        gates[k] = (pos * span + span / 2 - 0.5, depth - level)
        if k:
            gate_parent[k] = (k - 1) // 2
    experts = np.column_stack([np.arange(n_experts, dtype=float), np.zeros(n_experts)])
    # Expert m hangs under the last-level gate whose subtree covers it (no gate at depth 0).
    first_leaf_gate = 2 ** (depth - 1) - 1 if depth else 0
    expert_parent = np.array([first_leaf_gate + m // 2 if depth else -1 for m in range(n_experts)])
    return gates, experts, gate_parent, expert_parent


def gates_figure(tl: RecordingTimeline, index: int | None, thresholds_mmh: Sequence[float]) -> go.Figure:
    """The gate probabilities p(y >= h_k) of the current window drawn as the tree, each gate
    labelled with its threshold; leaves show each expert's weight and range."""
    if index is not None and tl.mismatch:
        return _empty("Gate probabilities", "no estimate: the model was trained on other features")
    post = tl.posterior
    if index is None or post["gate_probs"].shape[1] == 0 and post["expert_weights"].shape[1] == 0:
        return _empty("Gate probabilities", "waiting for the first complete window")
    k = post["gate_probs"].shape[1]
    depth = int(round(np.log2(k + 1)))
    gates, experts, gate_parent, expert_parent = tree_layout(depth)
    p = post["gate_probs"][index]
    w = post["expert_weights"][index]
    fig = _fig("Gate probabilities p(y ≥ h)")
    ex, ey = [], []
    for g in range(k):
        if gate_parent[g] >= 0:
            ex += [gates[gate_parent[g], 0], gates[g, 0], None]
            ey += [gates[gate_parent[g], 1], gates[g, 1], None]
    for m in range(len(experts)):
        if expert_parent[m] >= 0:
            ex += [gates[expert_parent[m], 0], experts[m, 0], None]
            ey += [gates[expert_parent[m], 1], experts[m, 1], None]
    fig.add_trace(go.Scatter(x=ex, y=ey, mode="lines", line=dict(color="#999", width=1), hoverinfo="skip"))
    sorted_h = np.sort(np.asarray(thresholds_mmh, float))
    bounds = np.concatenate([[0.0], sorted_h, [np.inf]])
    if k:
        fig.add_trace(go.Scatter(
            x=gates[:, 0], y=gates[:, 1], mode="markers+text",
            marker=dict(size=30, color=p.tolist(), cmin=0, cmax=1, colorscale="RdBu_r",
                        line=dict(color="#333", width=1)),
            text=[f"{pi:.2f}" for pi in p], textposition="middle center",
            # White labels on the dark ends of the colour scale, black in the pale middle.
            textfont=dict(size=9, color=["white" if abs(pi - 0.5) > 0.3 else "black" for pi in p]),
            hovertext=[f"gate {g + 1}: h = {thresholds_mmh[g]:g} mm/h, p(y ≥ h) = {p[g]:.3f}" for g in range(k)],
            hoverinfo="text"))
        for g in range(k):  # the threshold beside its gate, clear of the marker
            fig.add_annotation(x=gates[g, 0], y=gates[g, 1], text=f"h={thresholds_mmh[g]:g}", xanchor="right",
                               xshift=-17, showarrow=False, font=dict(size=9))
    fig.add_trace(go.Bar(x=experts[:, 0], y=0.7 * w, base=-0.85, width=0.5,
                         marker_color=[_EXPERT_COLORS[m % len(_EXPERT_COLORS)] for m in range(len(w))],
                         hovertext=[f"expert {m + 1}: weight {w[m]:.3f}" for m in range(len(w))], hoverinfo="text"))
    for m in range(len(w)):
        hi = "∞" if not np.isfinite(bounds[m + 1]) else f"{bounds[m + 1]:g}"
        fig.add_annotation(x=experts[m, 0], y=-1.1, text=f"e{m + 1} {w[m]:.2f}<br>[{bounds[m]:g},{hi})",
                           showarrow=False, font=dict(size=8))
    fig.update_xaxes(visible=False, range=[-0.7, len(experts) - 0.3])
    fig.update_yaxes(visible=False, range=[-1.45, depth + 0.6])
    return fig


def mixture_figure(tl: RecordingTimeline, index: int | None, *, grid_mmh: np.ndarray, support_mmh: tuple[float, float],
                   pdfs: np.ndarray | None, cutoff: float = CUTOFF.default) -> go.Figure:
    """The mixture pdf of the current window with each expert's weighted Gaussian (dashed), the
    prediction, its +- window (shaded) and the target; an uncertain window (error probability at
    or above ``cutoff``) shows its 5-95 % range instead of the prediction.

    ``pdfs``: (M, G) weighted component densities of this window on ``grid_mmh``.
    """
    if index is not None and tl.mismatch:
        return _empty("Mixture pdf", "no estimate: the model was trained on other features")
    if index is None or pdfs is None:
        return _empty("Mixture pdf", "waiting for the first complete window")
    post = tl.posterior
    pred, err = post["prediction_mmh"][index], post["error_prob"][index]
    est = window_estimate(tl, index, cutoff)
    total = pdfs.sum(axis=0)
    x_lo, x_hi = mixture_view(tl, index, support_mmh)
    fig = _fig("Mixture pdf and experts")
    if est.uncertain:  # the range the mixture spreads over, not a number
        fig.add_vrect(x0=post["band_lo_mmh"][index], x1=post["band_hi_mmh"][index], fillcolor="#9e9e9e",
                      opacity=0.2, line_width=0)
    else:
        lo, hi = _window(tl, index, pred)
        fig.add_vrect(x0=lo, x1=hi, fillcolor="#ffd54f", opacity=0.35, line_width=0)
    for m in range(pdfs.shape[0]):
        if post["expert_weights"][index, m] > 1e-4:
            fig.add_trace(go.Scatter(x=grid_mmh, y=pdfs[m], mode="lines",
                                     line=dict(color=_EXPERT_COLORS[m % len(_EXPERT_COLORS)], width=1, dash="dash"),
                                     name=f"e{m + 1}"))
    fig.add_trace(go.Scatter(x=grid_mmh, y=total, mode="lines", line=dict(color="black", width=2), name="mixture"))
    target = tl.target_mmh[index]
    if np.isfinite(target):
        fig.add_vline(x=target, line=dict(color="#2e7d32", width=1, dash="dot"))
    if est.uncertain:
        fig.add_annotation(x=0.02, y=1.0, xref="paper", yref="paper", showarrow=False, xanchor="left",
                           text=f"uncertain, P(err)={err:.0%}: 5–95 % {post['band_lo_mmh'][index]:.1f}–"
                                f"{post['band_hi_mmh'][index]:.1f} mm/h", font=dict(size=9, color="#616161"))
    else:
        fig.add_vline(x=pred, line=dict(color="#c62828", width=2))
        fig.add_annotation(x=pred, y=1.0, yref="paper", text=f"{pred:.1f} mm/h, P(err)={err:.0%}", showarrow=False,
                           xanchor="left", font=dict(size=9, color="#c62828"))
    fig.update_xaxes(range=[x_lo, x_hi], title=dict(text="rain rate (mm/h)", font=dict(size=9)))
    fig.update_yaxes(title=dict(text="pdf", font=dict(size=9)))
    return fig


def mixture_view(tl: RecordingTimeline, index: int, support_mmh: tuple[float, float]) -> tuple[float, float]:
    """The rain-rate range the mixture panel shows: where most of the mixture lies (up to 1.2 x its
    95 % quantile, at least 1.5 x the prediction and 20 mm/h), not all of the support (broad tails
    would squash the peak)."""
    pred = float(tl.posterior["prediction_mmh"][index])
    hi = float(tl.posterior["band_hi_mmh"][index])
    q95 = hi if np.isfinite(hi) else support_mmh[1]
    return float(support_mmh[0]), float(min(support_mmh[1], max(1.2 * q95, 1.5 * pred, 20.0)))


def _window(tl: RecordingTimeline, index: int, pred: float) -> tuple[float, float]:
    return float(tl.posterior["window_lo_mmh"][index]), float(tl.posterior["window_hi_mmh"][index])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def _band_polygons(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, mask: np.ndarray) -> tuple[list, list]:
    """One closed polygon per run of ``mask`` (separated by None: plotly fills each on its own)."""
    xs: list = []
    ys: list = []
    for a, b in _runs(mask & np.isfinite(lo) & np.isfinite(hi)):
        sl = slice(a, b + 1)
        xs += [*x[sl], *x[sl][::-1], None]
        ys += [*hi[sl], *lo[sl][::-1], None]
    return xs, ys


#: Shading of the windows that are not rows of the problem file: (fill colour, legend name).
KIND_SHADES = {"transition": ("rgba(255,152,0,0.28)", "set-point change"),
               "trimmed": ("rgba(120,120,120,0.14)", "ground truth trimmed")}


def trace_figure(tl: RecordingTimeline, index: int | None, t_now_s: float, *,
                 cutoff: float = CUTOFF.default) -> dict:
    """Disdrometer raw (dots) and filtered (line), the predicted rain with its 5-95 % band over
    time, and a cursor at the current time. Times relative to the recording start, s.

    Only the windows the model stands behind (error probability below ``cutoff``) make the
    ``predicted`` line and its red band; the uncertain ones are drawn as a grey band (their 5-95 %
    range) and do not break or pull down the line. Windows that span a set-point change or lie in
    the trimmed part of the ground truth are shaded (:data:`KIND_SHADES`).

    Returned as plotly's JSON structure (``{"data": [...], "layout": {...}}``, what the browser
    gets): everything but the cursor and the current window's marker is built once per timeline
    and cutoff (:func:`_trace_base`, ~100 shapes: tens of ms through plotly), the moment is added to
    it here, so a view playing at its own time costs a dict and not a figure per panel update."""
    base = _trace_base(tl, cutoff)
    t0 = float(tl.frame_t_s[0]) if len(tl.frame_t_s) else 0.0
    data = list(base["data"])
    layout = dict(base["layout"])
    cursor = {"type": "line", "x0": t_now_s - t0, "x1": t_now_s - t0, "xref": "x", "y0": 0, "y1": 1,
              "yref": "y domain", "line": {"color": "black", "width": 1.5}}
    layout["shapes"] = [*layout.get("shapes", ()), cursor]
    tw = tl.window_end_s - t0
    if index is not None and len(tw) > index and bool(certain_mask(tl, cutoff)[index]):
        data.append({"type": "scatter", "x": [float(tw[index])], "y": [float(tl.posterior["prediction_mmh"][index])],
                     "mode": "markers", "showlegend": False, "name": "current window",
                     "marker": {"size": 8, "color": "#c62828", "line": {"color": "black", "width": 1}}})
    return {"data": data, "layout": layout}


#: Trace figures (without their moment) kept, by timeline and cutoff.
TRACE_BASES = 16
_trace_bases: OrderedDict[tuple[int, float], tuple[RecordingTimeline, dict]] = OrderedDict()
_trace_bases_lock = threading.Lock()


def _trace_base(tl: RecordingTimeline, cutoff: float) -> dict:
    """The trace of ``tl`` at ``cutoff`` without cursor and marker, as plotly JSON (shared: read only)."""
    key = (id(tl), float(cutoff))
    with _trace_bases_lock:
        hit = _trace_bases.get(key)
        if hit is not None and hit[0] is tl:
            _trace_bases.move_to_end(key)
            return hit[1]
    base = _plain(json.loads(_trace_base_figure(tl, cutoff).to_json()))
    with _trace_bases_lock:
        _trace_bases[key] = (tl, base)  # the timeline kept alive with it: its id is not reused meanwhile
        while len(_trace_bases) > TRACE_BASES:
            _trace_bases.popitem(last=False)
    return base


def _plain(obj: Any) -> Any:
    """Plotly's JSON with its typed arrays (``{"dtype", "bdata"}``, base64) as plain lists, so that
    the structure reads like a figure's (``fig["data"][k]["y"]`` are numbers)."""
    if isinstance(obj, dict):
        if set(obj) >= {"dtype", "bdata"} and isinstance(obj["bdata"], str):
            values = np.frombuffer(base64.b64decode(obj["bdata"]), dtype=np.dtype(obj["dtype"]))
            if "shape" in obj:
                values = values.reshape([int(n) for n in str(obj["shape"]).split(",")])
            if values.dtype.kind == "f":  # JSON has no NaN: null, as plotly writes it
                return [v if math.isfinite(v) else None for v in values.tolist()]
            return values.tolist()
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    return obj


def _trace_base_figure(tl: RecordingTimeline, cutoff: float) -> go.Figure:
    t0 = float(tl.frame_t_s[0]) if len(tl.frame_t_s) else 0.0
    fig = _fig("Rain rate over time")
    tw = tl.window_end_s - t0
    for kind, (colour, name) in KIND_SHADES.items():
        runs = _runs(np.asarray(tl.kind) == kind) if len(tl.kind) == len(tw) else []
        for a, b in runs:
            fig.add_vrect(x0=tw[a], x1=tw[b], fillcolor=colour, line_width=0, layer="below")
        if runs:  # a legend entry for the shading
            fig.add_trace(go.Scatter(x=[None], y=[None], mode="markers", name=name,
                                     marker=dict(size=9, symbol="square", color=colour)))
    # The disdrometer behind (light dots, the filtered line), the model's estimates on top.
    fig.add_trace(go.Scatter(x=tl.trace.t_s - t0, y=tl.trace.raw_mmh, mode="markers",
                             marker=dict(size=3, color="rgba(31,119,180,0.45)"), name="disdrometer raw"))
    fig.add_trace(go.Scatter(x=tl.trace.t_s - t0, y=tl.trace.filtered_mmh, mode="lines",
                             line=dict(color="#ff7f0e", width=1.5), name="filtered", connectgaps=False))
    certain = certain_mask(tl, cutoff) if len(tw) else np.zeros(0, bool)
    pred = tl.posterior["prediction_mmh"]
    if len(tw) and np.any(np.isfinite(pred)):
        uncertain = np.isfinite(pred) & ~certain
        for mask, fill, name in ((certain, "rgba(198,40,40,0.18)", "5-95 %"),
                                 (uncertain, "rgba(97,97,97,0.35)", f"uncertain (P(err) ≥ {cutoff:g})")):
            xs, ys = _band_polygons(tw, tl.posterior["band_lo_mmh"], tl.posterior["band_hi_mmh"], mask)
            if xs:
                fig.add_trace(go.Scatter(x=xs, y=ys, fill="toself", fillcolor=fill, line=dict(width=0),
                                         hoverinfo="skip", name=name))
        fig.add_trace(go.Scatter(x=tw[certain], y=pred[certain], mode="lines",
                                 line=dict(color="#c62828", width=2), name="predicted"))
    span = max(float(tl.frame_t_s[-1] - t0) if len(tl.frame_t_s) else 1.0, 1.0)
    # Scale to the measured rain, not to the tails of very uncertain mixtures (the band may reach
    # the top of the support where the model knows nothing).
    measured = np.concatenate([tl.trace.raw_mmh, tl.target_mmh[np.isfinite(tl.target_mmh)]])
    y_top = max(20.0, 1.5 * float(np.nanmax(measured)) if measured.size else 20.0)
    fig.update_xaxes(range=[-0.02 * span, 1.02 * span], title=dict(text="time in recording (s)", font=dict(size=9)))
    fig.update_yaxes(title=dict(text="mm/h", font=dict(size=9)), range=[0, y_top])
    fig.update_layout(showlegend=True, legend=dict(orientation="h", y=-0.3, font=dict(size=7)))
    if tl.mismatch:
        fig.add_annotation(text="no estimate: the model was trained on other features", showarrow=False,
                           x=0.5, y=0.95, xref="paper", yref="paper", font=dict(size=9, color="#b71c1c"))
    return fig


def prediction_markdown(tl: RecordingTimeline, index: int | None, t_now_s: float, *,
                        cutoff: float = CUTOFF.default) -> str:
    """The estimate of the current window as markdown (:meth:`app.estimate.Estimate.headline`):
    the prediction with its +- window and error probability, or *uncertain* with the mixture's
    5-95 % range at or above ``cutoff``, or why there is no estimate; and the window's target."""
    t0 = float(tl.frame_t_s[0]) if len(tl.frame_t_s) else 0.0
    head = f"**t = {t_now_s - t0:7.1f} s**"
    if index is None:
        return head + "  \nno complete window yet"
    est = window_estimate(tl, index, cutoff)
    target = tl.target_mmh[index]
    tgt = f"{target:.1f} mm/h" if np.isfinite(target) else "n/a (no ground truth here)"
    kind = f"  \n*{KIND_NOTES[est.kind]}*" if est.kind in KIND_NOTES else ""
    if est.mismatch:
        return f"{head}  \n**No estimate**: {est.mismatch}.{kind}  \ndisdrometer {tgt}"
    if not est.has_number:
        return head + "  \nno model loaded"
    if est.uncertain:
        return (f"{head}  \n**uncertain** (error probability **{est.error_prob:.0%}**) · 5–95 %: "
                f"{est.band_lo_mmh:.1f}–{est.band_hi_mmh:.1f} mm/h{kind}  \ndisdrometer {tgt}")
    return (f"{head}  \n**Prediction {est.prediction_mmh:.1f} mm/h** (window {est.window_lo_mmh:.1f}–"
            f"{est.window_hi_mmh:.1f})  \nerror probability **{est.error_prob:.0%}** · disdrometer {tgt}{kind}")
