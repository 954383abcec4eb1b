"""Ego trajectories: a parked vehicle, or a figure-of-eight driven at constant speed.

The vehicle drives on the flat floor, so a pose is a position (x, y) in the world frame
(``map``/``odom``) plus a yaw; the sensor frame differs from ``base_link`` only by the mount
offset. The figure-of-eight is a lemniscate of Gerono ``x = a sin(phi), y = b sin(phi) cos(phi)``,
re-parametrized by arc length so the speed is constant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """Vehicle pose: ``position_m`` (3,) of base_link in the world, ``yaw_rad``, and the
    velocity (m/s, world frame) and yaw rate (rad/s) for odometry."""

    position_m: np.ndarray
    yaw_rad: float
    velocity_mps: np.ndarray
    yaw_rate_rps: float

    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        return (0.0, 0.0, math.sin(self.yaw_rad / 2.0), math.cos(self.yaw_rad / 2.0))

    def rotation(self) -> np.ndarray:
        """(3, 3) rotation from the vehicle frame to the world frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def body_velocity(self) -> tuple[float, float, float]:
        """Velocity in the vehicle frame (what nav_msgs/Odometry's twist carries)."""
        v = self.rotation().T @ self.velocity_mps
        return (float(v[0]), float(v[1]), float(v[2]))


class Stationary:
    """A parked vehicle at ``position`` facing ``yaw_rad``."""

    platform = "stationary"

    def __init__(self, position_m: tuple[float, float] = (0.0, 0.0), yaw_rad: float = 0.0) -> None:
        self._pose = Pose(np.array([position_m[0], position_m[1], 0.0]), float(yaw_rad), np.zeros(3), 0.0)

    def pose(self, t_s: float) -> Pose:
        return self._pose


class FigureOfEight:
    """A figure-of-eight of half-length ``half_length_m`` and half-width ``half_width_m`` around
    ``centre_m``, driven at ``speed_mps`` (starting at the centre, heading along +x)."""

    platform = "moving"

    def __init__(self, *, half_length_m: float = 15.0, half_width_m: float = 8.0, speed_mps: float = 3.0,
                 centre_m: tuple[float, float] = (0.0, 0.0)) -> None:
        self.a, self.b = float(half_length_m), float(half_width_m)
        self.speed = float(speed_mps)
        self.centre = np.array([centre_m[0], centre_m[1]], dtype=float)
        phi = np.linspace(0.0, 2.0 * np.pi, 4097)
        dx = self.a * np.cos(phi)
        dy = self.b * np.cos(2.0 * phi)
        ds = np.hypot(dx, dy)
        self._phi = phi
        self._s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(phi))])
        self.lap_m = float(self._s[-1])

    def _xy(self, phi: float) -> np.ndarray:
        return self.centre + np.array([self.a * math.sin(phi), self.b * math.sin(phi) * math.cos(phi)])

    def _phi_at(self, t_s: float) -> float:
        s = (self.speed * t_s) % self.lap_m
        return float(np.interp(s, self._s, self._phi))

    def pose(self, t_s: float) -> Pose:
        """Pose at ``t_s`` seconds after the start of the drive."""
        phi = self._phi_at(t_s)
        dx, dy = self.a * math.cos(phi), self.b * math.cos(2.0 * phi)
        ddx, ddy = -self.a * math.sin(phi), -2.0 * self.b * math.sin(2.0 * phi)
        yaw = math.atan2(dy, dx)
        norm = math.hypot(dx, dy)
        # Curvature of the path times speed gives the yaw rate.
        yaw_rate = self.speed * (dx * ddy - dy * ddx) / max(norm ** 3, 1e-9)
        xy = self._xy(phi)
        vel = self.speed * np.array([dx / norm, dy / norm, 0.0])
        return Pose(np.array([xy[0], xy[1], 0.0]), yaw, vel, float(yaw_rate))
