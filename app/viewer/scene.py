"""Geometry and colours of the 3D view: intensity colours, crop and exclusion box edges."""

from __future__ import annotations

import numpy as np

#: Height of the sensor above the ground grid drawn in the view (m; a roof-mounted sensor).
SENSOR_HEIGHT_M = 1.95


def intensity_colors(intensity: np.ndarray) -> np.ndarray:
    """(N,) intensities -> (N, 3) uint8 colours, scaled per scan from red at the minimum to
    purple at the maximum (the paper's Fig. 2; a scan of equal intensities is all red)."""
    from app.viewer.colouring import colour_values

    v = np.asarray(intensity, dtype=np.float32)
    if v.size == 0:
        return np.zeros((0, 3), np.uint8)
    return colour_values(v, float(v.min()), float(v.max()), "paper")


def box_edges(size_m: float, z_min_m: float, z_max_m: float) -> np.ndarray:
    """The 12 edges of the crop box centred on the sensor: (12, 2, 3) segment end points, m."""
    h = 0.5 * size_m
    corners = np.array([[x, y, z] for z in (z_min_m, z_max_m) for y in (-h, h) for x in (-h, h)], dtype=np.float32)
    pairs = [(0, 1), (2, 3), (0, 2), (1, 3), (4, 5), (6, 7), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    return np.stack([corners[[a, b]] for a, b in pairs])


def box_edges_between(lower, upper) -> np.ndarray:
    """The 12 edges of the axis-aligned box ``lower``..``upper`` (x, y, z each, m): (12, 2, 3)."""
    (x0, y0, z0), (x1, y1, z1) = lower, upper
    corners = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], dtype=np.float32)
    pairs = [(0, 1), (2, 3), (0, 2), (1, 3), (4, 5), (6, 7), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    return np.stack([corners[[a, b]] for a, b in pairs])


def xyz(points: np.ndarray) -> np.ndarray:
    """(N, 3) float32 positions of a structured point array with fields x, y, z."""
    if points.dtype.names is None:
        return np.asarray(points, dtype=np.float32).reshape(-1, 3)
    out = np.empty((len(points), 3), dtype=np.float32)
    out[:, 0] = points["x"]
    out[:, 1] = points["y"]
    out[:, 2] = points["z"]
    return out
