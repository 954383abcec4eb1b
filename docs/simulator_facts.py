"""Print the simulator's figures and draw the README's rain plots.

Usage::

    python3 docs/simulator_facts.py [--seeds 12] [--frames 10] [--session DIR] [--out docs/img]

Tables (nothing here is fitted to them; the rain echoes come from the link budget, the ground
truth's fluctuation from the paper's two ground-truth facts, ``simulation.schedule``):

* ground truth over ``--seeds`` seeds of ``sim_primary.toml`` without frames: mean change of the
  filtered disdrometer trace between 10 s readings, and the target-vs-truth floor, per set point
  (``simulation.groundtruth_stats``);
* the same, and the mean true rate per set point, read from a written session (``--session``;
  default: the primary preset, seed 1, simulated into the session cache if it is not there, as
  ``rainfall experiment`` does), as a user's session would be read;
* rain points per frame of a parked VLS-128 per rate: in the 10 / 15 / 20 m crop boxes, within
  3 m, mean range and the reported reflectivity (median, mean) (``simulation.rain_stats``).

Figures (``--out``): ``rain-radial.png`` (points per frame vs horizontal distance, per rate) and
``rain-intensity.png`` (histogram of the integer reflectivity of the rain points, per rate).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rainfall_core.experiments.figures import find_chromium, html_to_png  # noqa: E402
from rainfall_core.fileio import atomic_write_text  # noqa: E402
from rainfall_core.simulation import load_preset  # noqa: E402
from rainfall_core.simulation.groundtruth_stats import (  # noqa: E402
    filtered_trace_change_mmh,
    ground_truth_floor_mmh,
    segment_mean_rates,
    session_facts,
)
from rainfall_core.simulation.rain_stats import rain_point_profile  # noqa: E402

RATES = (8.0, 15.0, 30.0, 50.0)
PRIMARY = ROOT / "sample_configs" / "sim_primary.toml"


def _rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(list(values)))))


def _png(fig, out: Path, name: str, width: int, height: int) -> None:
    html = out / f"{name}.html"
    atomic_write_text(html, fig.to_html(include_plotlyjs=True, full_html=True, config={"displayModeBar": False}))
    chromium = find_chromium()
    png = out / f"{name}.png"
    if chromium is not None and html_to_png(html, png, width=width, height=height, chromium=chromium):
        html.unlink()
        print(f"wrote {png}")
    else:
        print(f"wrote {html} (no PNG: chromium missing or failed)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12, help="ground-truth seeds (default 12)")
    ap.add_argument("--frames", type=int, default=10, help="simulated frames per rate (default 10)")
    ap.add_argument("--session", type=Path, default=None, help="a written simulated session (default: the "
                    "primary preset, seed 1, from the session cache)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="folder of the PNG figures")
    args = ap.parse_args()

    primary = load_preset(PRIMARY)
    change = filtered_trace_change_mmh(primary, range(args.seeds))
    floor = ground_truth_floor_mmh(primary, range(args.seeds))
    lagged = ground_truth_floor_mmh(primary, range(args.seeds), centre=False)
    means = segment_mean_rates(primary, range(args.seeds))
    print(f"Ground truth, sim_primary.toml, {args.seeds} seeds (readings centred on their interval)")
    print("| set point (mm/h) | trace change per 10 s (mm/h) | floor (mm/h) | floor, readings not centred | "
          "segment means of the true rate (mm/h) |")
    print("|---|---|---|---|---|")
    for rate in change:
        m = np.asarray(means[rate])
        print(f"| {rate:g} | {change[rate]:.2f} | {floor[rate]:.2f} | {lagged[rate]:.2f} | "
              f"{m.mean():.2f} ({m.min():.1f}-{m.max():.1f}) |")
    print(f"| mean | {np.mean(list(change.values())):.2f} | {_rms(floor.values()):.2f} (RMS) | "
          f"{_rms(lagged.values()):.2f} (RMS) | |")

    session = args.session
    if session is None:
        from rainfall_core.simulation.cache import simulated_session

        session, reused = simulated_session(PRIMARY, 1, progress=True)
        print(f"\n{'cached' if reused else 'freshly simulated'} session {session}")
    facts = session_facts(session)
    print(f"\nFrom the session's files ({Path(session).name}): disdrometer log, truth table, manifest")
    print("| set point (mm/h) | trace change per 10 s (mm/h) | floor (mm/h) | mean true rate (mm/h) per segment |")
    print("|---|---|---|---|")
    for rate, f in facts.items():
        print(f"| {rate:g} | {f['trace_change_mmh']:.2f} | {f['floor_mmh']:.2f} | "
              + ", ".join(f"{m:.2f}" for m in f["segment_means_mmh"]) + " |")
    print(f"| mean | {np.mean([f['trace_change_mmh'] for f in facts.values()]):.2f} | "
          f"{_rms(f['floor_mmh'] for f in facts.values()):.2f} (RMS) | |")

    profiles = rain_point_profile(primary.sensor, RATES, frames=args.frames, rain=primary.rain)
    print(f"\nRain points per frame, parked VLS-128 in the hall, {args.frames} frames per rate")
    print("| rate (mm/h) | 10 m box | 15 m box | 20 m box | within 3 m (10 m box) | mean range (m) | "
          "reflectivity median / mean |")
    print("|---|---|---|---|---|---|---|")
    for p in profiles:
        c = p.box_counts
        centres = 0.5 * (p.edges_m[1:] + p.edges_m[:-1])
        near = float(p.per_frame[centres < 3.0].sum() / max(p.per_frame[centres < 5.0 * np.sqrt(2)].sum(), 1e-9))
        print(f"| {p.rate_mmh:g} | {c[10.0]:.0f} | {c[15.0]:.0f} | {c[20.0]:.0f} | {100 * near:.0f} % | "
              f"{p.mean_range_m:.2f} | {p.intensity_median:.0f} / {p.intensity_mean:.2f} |")

    import plotly.graph_objects as go

    args.out.mkdir(parents=True, exist_ok=True)
    fig = go.Figure()
    for p in profiles:
        centres = 0.5 * (p.edges_m[1:] + p.edges_m[:-1])
        width = float(p.edges_m[1] - p.edges_m[0])
        fig.add_trace(go.Scatter(x=centres, y=p.per_frame / width, mode="lines+markers", name=f"{p.rate_mmh:g} mm/h"))
    for half in (5.0, 7.5, 10.0):
        fig.add_vline(x=half, line_dash="dot", line_color="grey",
                      annotation_text=f"{2 * half:g} m box edge", annotation_position="top")
    fig.update_layout(title="Simulated rain points per frame vs horizontal distance (VLS-128, parked, z -1..4 m; "
                            "link budget, nothing fitted)",
                      xaxis_title="horizontal distance from the sensor (m)",
                      yaxis_title="rain points per frame per metre", width=900, height=500,
                      template="plotly_white", legend_title="rain rate")
    _png(fig, args.out, "rain-radial", 900, 500)

    fig = go.Figure()
    top = 1 + max(int(np.flatnonzero(p.intensity_counts > 0.001 * p.intensity_counts.sum()).max()) for p in profiles)
    for p in profiles:
        share = p.intensity_counts[:top + 1] / max(p.intensity_counts.sum(), 1e-9)
        fig.add_trace(go.Bar(x=np.arange(top + 1), y=100 * share, name=f"{p.rate_mmh:g} mm/h"))
    fig.update_layout(title="Reported reflectivity of the simulated rain points (VLS-128 byte: 0-110 = 0-100 %; "
                            "10 m box)", barmode="group", xaxis_title="reflectivity byte (integer)",
                      yaxis_title="share of the rain points (%)", width=900, height=450, template="plotly_white",
                      legend_title="rain rate", xaxis=dict(dtick=1))
    _png(fig, args.out, "rain-intensity", 900, 450)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
