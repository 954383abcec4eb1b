"""Print the simulator's calibration figures and draw the README's rain-points-vs-distance plot.

Usage::

    python3 docs/simulator_facts.py [--seeds 12] [--frames 10] [--out docs/img]

Two tables, both from the shipped presets (no lidar model involved):

* ground truth (``sim_primary.toml``): mean change of the filtered disdrometer trace between
  10 s readings and the ground-truth floor, per set point (``simulation.groundtruth_stats``);
* rain points per frame in the 10 / 15 / 20 m crop boxes of a parked VLS-128, per rate
  (``simulation.rain_stats``), and ``rain-radial.png``: points per frame vs horizontal distance.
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
from rainfall_core.simulation.groundtruth_stats import filtered_trace_change_mmh, ground_truth_floor_mmh  # noqa: E402
from rainfall_core.simulation.rain_stats import rain_point_profile  # noqa: E402

RATES = (8.0, 15.0, 30.0, 50.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12, help="ground-truth seeds (default 12)")
    ap.add_argument("--frames", type=int, default=10, help="simulated frames per rate (default 10)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img", help="folder of rain-radial.png")
    args = ap.parse_args()

    primary = load_preset(ROOT / "sample_configs" / "sim_primary.toml")
    change = filtered_trace_change_mmh(primary, range(args.seeds))
    floor = ground_truth_floor_mmh(primary, range(args.seeds))
    print(f"Ground truth, sim_primary.toml, {args.seeds} seeds")
    print("| set point (mm/h) | trace change per 10 s (mm/h) | floor (mm/h) |")
    print("|---|---|---|")
    for rate in change:
        print(f"| {rate:g} | {change[rate]:.2f} | {floor[rate]:.2f} |")
    print(f"| mean | {np.mean(list(change.values())):.2f} | {np.sqrt(np.mean(np.square(list(floor.values())))):.2f} (RMS) |")

    profiles = rain_point_profile(primary.sensor, RATES, frames=args.frames, rain=primary.rain)
    print(f"\nRain points per frame, parked VLS-128 in the hall, {args.frames} frames per rate")
    print("| rate (mm/h) | 10 m box | 15 m box | 20 m box | 15 m / 10 m | 20 m / 10 m |")
    print("|---|---|---|---|---|---|")
    for p in profiles:
        c = p.box_counts
        print(f"| {p.rate_mmh:g} | {c[10.0]:.0f} | {c[15.0]:.0f} | {c[20.0]:.0f} | {c[15.0] / c[10.0]:.2f} | "
              f"{c[20.0] / c[10.0]:.2f} |")

    import plotly.graph_objects as go

    fig = go.Figure()
    for p in profiles:
        centres = 0.5 * (p.edges_m[1:] + p.edges_m[:-1])
        width = float(p.edges_m[1] - p.edges_m[0])
        fig.add_trace(go.Scatter(x=centres, y=p.per_frame / width, mode="lines+markers", name=f"{p.rate_mmh:g} mm/h"))
    for half in (5.0, 7.5, 10.0):
        fig.add_vline(x=half, line_dash="dot", line_color="grey",
                      annotation_text=f"{2 * half:g} m box edge", annotation_position="top")
    fig.update_layout(title="Simulated rain points per frame vs horizontal distance (VLS-128, parked, z -1..4 m)",
                      xaxis_title="horizontal distance from the sensor (m)",
                      yaxis_title="rain points per frame per metre", width=900, height=500,
                      template="plotly_white", legend_title="rain rate")
    args.out.mkdir(parents=True, exist_ok=True)
    html = args.out / "rain-radial.html"
    atomic_write_text(html, fig.to_html(include_plotlyjs=True, full_html=True, config={"displayModeBar": False}))
    chromium = find_chromium()
    png = args.out / "rain-radial.png"
    if chromium is not None and html_to_png(html, png, width=900, height=500, chromium=chromium):
        html.unlink()
        print(f"\nwrote {png}")
    else:
        print(f"\nwrote {html} (no PNG: chromium missing or failed)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
