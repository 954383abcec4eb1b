"""Point colours of the 3D view: colour by any field of the cloud, a few colour maps, per-scan or
fixed range, and the colour bar that says what a colour means.

Fields: ``intensity``, ``range`` (distance from the sensor, m), ``height`` (z, m), and where the
cloud has them ``ring``, ``return_type`` and ``label``. The default is the paper's Fig. 2:
intensity, scaled per scan from red at the scan's minimum to purple at its maximum. ``range``
``"scan"`` scales each drawn set of points (one frame, or the last N accumulated) to its own
minimum and maximum; ``"fixed"`` uses the given ``lo``..``hi`` (values outside are clamped), so
colours compare across frames and rain rates.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from functools import cache, lru_cache

import numpy as np

#: Fields the view can colour by (those a cloud lacks are offered only when present).
FIELDS = ("intensity", "range", "height", "ring", "return_type", "label")
#: Colour maps: the paper's red-to-purple hue ramp first (the default), then standard ones.
COLOUR_MAPS = ("paper", "viridis", "turbo", "plasma", "cividis", "greys")
RANGE_MODES = ("scan", "fixed")
#: Unit of each field for the colour bar.
FIELD_UNITS = {"intensity": "", "range": "m", "height": "m", "ring": "", "return_type": "", "label": ""}
#: Hue of the highest value of a scan in the paper's map: 0 is red, 0.8 purple (Fig. 2).
_PURPLE_HUE = 0.8
LUT_SIZE = 256
#: Most frames the view accumulates (their union is drawn).
MAX_ACCUMULATE = 50


@dataclass(frozen=True)
class Colouring:
    """How a view colours its points. ``accumulate``: draw the last N frames together (1 = only
    the current one)."""

    field: str = "intensity"
    colour_map: str = "paper"
    range_mode: str = "scan"
    lo: float = 0.0
    hi: float = 100.0
    accumulate: int = 1

    def __post_init__(self) -> None:
        if self.field not in FIELDS:
            raise ValueError(f"colour field must be one of {', '.join(FIELDS)}, got '{self.field}'")
        if self.colour_map not in COLOUR_MAPS:
            raise ValueError(f"colour map must be one of {', '.join(COLOUR_MAPS)}, got '{self.colour_map}'")
        if self.range_mode not in RANGE_MODES:
            raise ValueError(f"colour range must be 'scan' or 'fixed', got '{self.range_mode}'")
        if not 1 <= int(self.accumulate) <= MAX_ACCUMULATE:
            raise ValueError(f"accumulate must be within 1..{MAX_ACCUMULATE} frames, got {self.accumulate}")


@cache
def lut(colour_map: str) -> np.ndarray:
    """(LUT_SIZE, 3) uint8 colours of ``colour_map``, from its low to its high end."""
    if colour_map == "paper":
        rgb = [colorsys.hsv_to_rgb(h, 1.0, 1.0) for h in np.linspace(0.0, _PURPLE_HUE, LUT_SIZE)]
        return (np.array(rgb) * 255).astype(np.uint8)
    import plotly.colors as pc

    scale = {"viridis": pc.sequential.Viridis, "turbo": pc.sequential.Turbo, "plasma": pc.sequential.Plasma,
             "cividis": pc.sequential.Cividis, "greys": pc.sequential.gray}[colour_map]
    stops = np.array([_rgb(c) for c in scale], dtype=float)  # (S, 3)
    x = np.linspace(0.0, 1.0, len(stops))
    t = np.linspace(0.0, 1.0, LUT_SIZE)
    return np.stack([np.interp(t, x, stops[:, k]) for k in range(3)], axis=1).round().astype(np.uint8)


def _rgb(colour: str) -> tuple[float, float, float]:
    colour = colour.strip()
    if colour.startswith("#"):
        return tuple(int(colour[i:i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]
    inner = colour[colour.index("(") + 1:colour.index(")")]
    return tuple(float(v) for v in inner.split(",")[:3])  # type: ignore[return-value]


def available_fields(points: np.ndarray) -> tuple[str, ...]:
    """The fields of :data:`FIELDS` this structured point array can be coloured by."""
    names = set(points.dtype.names or ())
    return tuple(f for f in FIELDS if f in ("range", "height") or f in names)


def field_values(points: np.ndarray, field: str) -> np.ndarray:
    """(N,) float values of ``field`` for a structured point array (zeros if the cloud lacks it)."""
    names = points.dtype.names or ()
    if field == "range":
        return np.sqrt(points["x"].astype(np.float64) ** 2 + points["y"].astype(np.float64) ** 2
                       + points["z"].astype(np.float64) ** 2)
    if field == "height":
        return points["z"].astype(np.float64)
    if field in names:
        return points[field].astype(np.float64)
    return np.zeros(len(points))


def value_range(values: np.ndarray, colouring: Colouring) -> tuple[float, float]:
    """(lo, hi) the colours span: the values' own extremes (``scan``) or the fixed range."""
    if colouring.range_mode == "fixed" or values.size == 0:
        return float(colouring.lo), float(colouring.hi)
    return float(values.min()), float(values.max())


def colour_values(values: np.ndarray, lo: float, hi: float, colour_map: str = "paper") -> np.ndarray:
    """(N,) values -> (N, 3) uint8 colours, ``lo`` at the map's low end and ``hi`` at its high end
    (clamped; lo == hi colours everything with the low end)."""
    v = np.asarray(values, dtype=np.float64)
    table = lut(colour_map)
    if v.size == 0:
        return np.zeros((0, 3), np.uint8)
    if not hi > lo:
        return np.broadcast_to(table[0], (v.size, 3)).copy()
    idx = np.clip((v - lo) * ((LUT_SIZE - 1) / (hi - lo)), 0, LUT_SIZE - 1).astype(np.intp)
    return table[idx]


def colour_points(points: np.ndarray, colouring: Colouring) -> tuple[np.ndarray, tuple[float, float]]:
    """Colours (N, 3) uint8 of a structured point array under ``colouring`` and the (lo, hi) used."""
    values = field_values(points, colouring.field)
    lo, hi = value_range(values, colouring)
    return colour_values(values, lo, hi, colouring.colour_map), (lo, hi)


#: Colour bars kept built (a plotly figure costs ~30 ms of CPU to build; every view re-sends its bar
#: as the per-scan range moves, and the ranges repeat: reflectivity is integer).
COLOUR_BAR_CACHE = 512


def colour_bar_figure(colouring: Colouring, lo: float, hi: float):
    """A slim plotly figure: the colour map from ``lo`` to ``hi`` with the field and its unit.

    Built once per (field, map, range mode, lo, hi) and shared by the views: do not change it."""
    return _colour_bar(colouring.field, colouring.colour_map, colouring.range_mode, float(lo), float(hi))


@lru_cache(maxsize=COLOUR_BAR_CACHE)
def _colour_bar(field: str, colour_map: str, range_mode: str, lo: float, hi: float):
    import plotly.graph_objects as go

    table = lut(colour_map)
    n = 64
    pick = table[np.linspace(0, LUT_SIZE - 1, n).astype(int)]
    scale = [[i / (n - 1), f"rgb({r},{g},{b})"] for i, (r, g, b) in enumerate(pick.tolist())]
    xs = np.linspace(lo, hi if hi > lo else lo + 1.0, n)
    unit = FIELD_UNITS.get(field, "")
    mode = "per scan" if range_mode == "scan" else "fixed"
    title = f"{field}{f' ({unit})' if unit else ''} · {mode}"
    fig = go.Figure(go.Heatmap(z=[xs], x=xs, y=[0], colorscale=scale, showscale=False, hoverinfo="x"))
    fig.update_layout(margin=dict(l=8, r=8, t=18, b=18), height=70, plot_bgcolor="white",
                      title=dict(text=title, font=dict(size=10), x=0.02, y=0.97))
    fig.update_yaxes(visible=False)
    fig.update_xaxes(tickfont=dict(size=9), nticks=6)
    return fig
