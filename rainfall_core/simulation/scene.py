"""Scenes built from analytic primitives, and vectorized ray casting against them.

World frame: x east/forward, y left, z up, floor at z = 0 (m). Primitives: infinite planes,
axis-aligned boxes (solid, or hollow when the ray starts inside, e.g. the hall's walls), and
vertical cylinders (pillars, posts). Each has a diffuse reflectivity, a label (0 static,
2 ego vehicle) and whether rain wets it.

The ego vehicle (body, cabin, roof rack) is defined in the vehicle frame ``base_link`` (origin on
the ground between the axles, x forward) and is cast in that frame, so it moves with the sensor.

:func:`cast` takes (B, 3) unit directions from one origin and returns the nearest hit per ray:
range (inf when nothing is hit), primitive index and cos(incidence). Cost is O(B) numpy work per
primitive; callers cast only the beams they need (the beams holding drops, or a decimated set).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import ConfigError

LABEL_STATIC = 0
LABEL_RAIN = 1
LABEL_EGO = 2
SCENE_NAMES = ("hall", "road")


@dataclass(frozen=True)
class Plane:
    """Infinite plane through ``point`` with unit ``normal``."""

    name: str
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    reflectivity: float = 0.2
    label: int = LABEL_STATIC
    wettable: bool = True


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lo..hi``. ``hollow``: rays from inside hit its inner faces (a room)."""

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    reflectivity: float = 0.3
    label: int = LABEL_STATIC
    wettable: bool = True
    hollow: bool = False


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder of ``radius`` around (cx, cy) from ``z0`` to ``z1`` (side surface only)."""

    name: str
    cx: float
    cy: float
    radius: float
    z0: float
    z1: float
    reflectivity: float = 0.3
    label: int = LABEL_STATIC
    wettable: bool = True


Primitive = Plane | Box | Cylinder


@dataclass(frozen=True)
class Scene:
    """A static world plus the ego vehicle.

    Attributes:
        name: ``hall`` or ``road``.
        world: primitives fixed in the world frame.
        vehicle: primitives fixed in the vehicle frame.
        sensor_mount_m: sensor origin in the vehicle frame (x, y, z).
        drive_area: (xmin, xmax, ymin, ymax) where the figure-of-eight may run.
    """

    name: str
    world: tuple[Primitive, ...]
    vehicle: tuple[Primitive, ...]
    sensor_mount_m: tuple[float, float, float]
    drive_area: tuple[float, float, float, float]

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        """World primitives followed by vehicle primitives (the index used in :class:`Hit`)."""
        return self.world + self.vehicle


@dataclass(frozen=True)
class Hit:
    """Nearest intersection per ray: ``range_m`` (B,) (inf: none), ``index`` (B,) (-1: none),
    ``cos_inc`` (B,) (cos of the angle between ray and surface normal)."""

    range_m: np.ndarray
    index: np.ndarray
    cos_inc: np.ndarray


def _plane(p: Plane, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(p.normal, dtype=float)
    dn = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (np.asarray(p.point) - o) @ n / dn
    t = np.where((t > 1e-9) & np.isfinite(t), t, np.inf)
    return t, np.abs(dn)


def _box(b: Box, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(b.lo, dtype=float)
    hi = np.asarray(b.hi, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    tmax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
    if b.hollow:
        # Exit point of a ray starting inside: the nearest far slab.
        axis = np.argmin(tmax, axis=1)
        t = tmax[np.arange(len(d)), axis]
        inside = np.all((o >= lo) & (o <= hi))
        t = np.where((t > 1e-9) & inside, t, np.inf)
    else:
        axis = np.argmax(tmin, axis=1)
        tn = tmin[np.arange(len(d)), axis]
        tf = tmax.min(axis=1)
        t = np.where((tn <= tf) & (tn > 1e-9), tn, np.inf)
    cos = np.abs(d[np.arange(len(d)), axis])
    return t, cos


def _cylinder(c: Cylinder, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ox, oy = o[0] - c.cx, o[1] - c.cy
    dx, dy = d[:, 0], d[:, 1]
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - c.radius ** 2
    disc = b * b - 4.0 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        t = (-b - sq) / (2.0 * a)
    z = o[2] + t * d[:, 2]
    ok = (disc >= 0) & (a > 1e-12) & (t > 1e-9) & (z >= c.z0) & (z <= c.z1)
    t = np.where(ok, t, np.inf)
    with np.errstate(invalid="ignore"):
        nx = (ox + t * dx) / c.radius
        ny = (oy + t * dy) / c.radius
        cos = np.abs(nx * dx + ny * dy)
    return t, np.where(ok, cos, 0.0)


def _cast_one(p: Primitive, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(p, Plane):
        return _plane(p, o, d)
    if isinstance(p, Box):
        return _box(p, o, d)
    return _cylinder(p, o, d)


def cast(prims: tuple[Primitive, ...], origin: np.ndarray, dirs: np.ndarray, *, index_offset: int = 0,
         hit: Hit | None = None) -> Hit:
    """Nearest hit of rays ``origin + t dirs`` (dirs (B, 3), unit) against ``prims``.

    ``hit``: an earlier result to merge with (e.g. world hits, then vehicle hits in the vehicle
    frame); ``index_offset`` is added to the indices of ``prims``.
    """
    o = np.asarray(origin, dtype=float)
    n = len(dirs)
    if hit is None:
        best = np.full(n, np.inf)
        idx = np.full(n, -1, dtype=np.int32)
        cos = np.zeros(n)
    else:
        best, idx, cos = hit.range_m.copy(), hit.index.copy(), hit.cos_inc.copy()
    for k, p in enumerate(prims):
        t, c = _cast_one(p, o, dirs)
        closer = t < best
        best = np.where(closer, t, best)
        idx = np.where(closer, k + index_offset, idx)
        cos = np.where(closer, c, cos)
    return Hit(range_m=best, index=idx, cos_inc=cos)


def vehicle_box_in_sensor_frame(scene: Scene) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """(box_min_m, box_max_m): the bounding box of the scene's vehicle boxes relative to the
    sensor (what a session manifest's ``[vehicle]`` declares), or None without a vehicle body."""
    boxes = [p for p in scene.vehicle if isinstance(p, Box)]
    if not boxes:
        return None
    mount = np.asarray(scene.sensor_mount_m, float)
    lo = [round(float(v), 6) for v in np.min([b.lo for b in boxes], axis=0) - mount]
    hi = [round(float(v), 6) for v in np.max([b.hi for b in boxes], axis=0) - mount]
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


def _vehicle() -> tuple[tuple[Primitive, ...], tuple[float, float, float]]:
    # A mid-size test car; the sensor sits on a roof rack 2.0 m above the ground.
    body = Box("vehicle-body", (-2.3, -0.9, 0.3), (2.3, 0.9, 1.45), reflectivity=0.5, label=LABEL_EGO)
    cabin = Box("vehicle-cabin", (-1.4, -0.8, 1.45), (0.9, 0.8, 1.85), reflectivity=0.4, label=LABEL_EGO)
    rack = Box("roof-rack", (-0.3, -0.6, 1.85), (0.3, 0.6, 1.9), reflectivity=0.15, label=LABEL_EGO)
    return (body, cabin, rack), (0.0, 0.0, 2.0)


def hall_scene() -> Scene:
    """An indoor rain hall like the NIED large-scale rainfall simulator.

    A 48 m x 72 m hall, 18 m high, concrete floor, steel roof trusses with the sprinkler grid,
    pillars along the walls, and the disdrometer on a post 6 m ahead and 6 m to the right of the
    parked vehicle (clear of the figure-of-eight).
    """
    world: list[Primitive] = [
        Plane("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), reflectivity=0.25),
        Box("hall-walls", (-36.0, -24.0, -1.0), (36.0, 24.0, 18.0), reflectivity=0.35, hollow=True, wettable=True),
    ]
    for i, x in enumerate(np.arange(-30.0, 31.0, 10.0)):
        world.append(Box(f"truss-{i}", (x - 0.25, -24.0, 14.5), (x + 0.25, 24.0, 15.5), reflectivity=0.3))
    for i, x in enumerate(np.arange(-30.0, 31.0, 12.0)):
        for side in (-1.0, 1.0):
            world.append(Cylinder(f"pillar-{i}-{'n' if side > 0 else 's'}", float(x), side * 22.5, 0.4, 0.0, 18.0,
                                  reflectivity=0.3))
    # The sprinkler grid hangs from the trusses: a thin slab under the roof.
    world.append(Box("sprinkler-grid", (-36.0, -24.0, 13.8), (36.0, 24.0, 13.9), reflectivity=0.1))
    world.append(Cylinder("disdrometer-post", 6.0, -6.0, 0.05, 0.0, 1.6, reflectivity=0.4))
    world.append(Box("disdrometer-head", (5.7, -6.2, 1.6), (6.3, -5.8, 1.85), reflectivity=0.5, wettable=True))
    vehicle, mount = _vehicle()
    return Scene("hall", tuple(world), vehicle, mount, drive_area=(-20.0, 20.0, -12.0, 12.0))


def road_scene() -> Scene:
    """An outdoor straight road: asphalt, kerbs, guard rails, lamp posts, a building front."""
    world: list[Primitive] = [
        Plane("road", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), reflectivity=0.12),
        Box("kerb-left", (-300.0, 6.0, 0.0), (300.0, 6.3, 0.15), reflectivity=0.3),
        Box("kerb-right", (-300.0, -6.3, 0.0), (300.0, -6.0, 0.15), reflectivity=0.3),
        Box("guard-rail", (-300.0, -7.0, 0.5), (300.0, -6.9, 0.8), reflectivity=0.6),
        Box("building", (-60.0, 14.0, 0.0), (80.0, 30.0, 12.0), reflectivity=0.35),
    ]
    for i, x in enumerate(np.arange(-120.0, 121.0, 30.0)):
        world.append(Cylinder(f"lamp-{i}", float(x), 8.0, 0.12, 0.0, 8.0, reflectivity=0.4))
    for i, x in enumerate(np.arange(-100.0, 101.0, 25.0)):
        world.append(Cylinder(f"tree-{i}", float(x) + 7.0, -11.0, 0.35, 0.0, 6.0, reflectivity=0.2))
    vehicle, mount = _vehicle()
    return Scene("road", tuple(world), vehicle, mount, drive_area=(-30.0, 30.0, -5.0, 5.0))


def make_scene(name: str) -> Scene:
    """The scene preset ``name`` (``hall`` or ``road``)."""
    if name == "hall":
        return hall_scene()
    if name == "road":
        return road_scene()
    raise ConfigError(f"unknown scene '{name}' (known: {', '.join(SCENE_NAMES)})")


def distance_to(p: Primitive, origin: np.ndarray) -> float:
    """A lower bound of the distance (m) from ``origin`` to any point of ``p``'s surface.

    Used to skip primitives that cannot matter within a radius: a ray leaving a convex region
    around the origin never re-enters it, so hits beyond the radius cannot hide nearer ones.
    """
    o = np.asarray(origin, dtype=float)
    if isinstance(p, Plane):
        return float(abs((o - np.asarray(p.point)) @ np.asarray(p.normal)))
    if isinstance(p, Box):
        lo, hi = np.asarray(p.lo), np.asarray(p.hi)
        if p.hollow and np.all((o >= lo) & (o <= hi)):
            return float(min(np.min(o - lo), np.min(hi - o)))
        return float(np.linalg.norm(np.maximum(np.maximum(lo - o, o - hi), 0.0)))
    dz = max(p.z0 - o[2], o[2] - p.z1, 0.0)
    dr = max(float(np.hypot(o[0] - p.cx, o[1] - p.cy)) - p.radius, 0.0)
    return float(np.hypot(dr, dz))
