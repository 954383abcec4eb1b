"""Sensor pose tracks (from odometry or tf) and rigid transforms of point clouds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import DataError


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Poses of ``child_frame_id`` in ``frame_id`` over time.

    Attributes:
        t_s: (T,) increasing unix seconds.
        pos_m: (T, 3) positions.
        quat_xyzw: (T, 4) unit quaternions, sign-aligned so consecutive ones are in the same hemisphere.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    quat_xyzw: np.ndarray
    frame_id: str = ""
    child_frame_id: str = ""
    where: str = "poses"

    @classmethod
    def from_samples(cls, t_s: np.ndarray, pos_m: np.ndarray, quat_xyzw: np.ndarray, *, frame_id: str = "",
                     child_frame_id: str = "", where: str = "poses") -> PoseTrack:
        """Sort by time, drop repeated stamps, normalize and sign-align the quaternions."""
        order = np.argsort(t_s, kind="stable")
        t, p, q = t_s[order], pos_m[order], quat_xyzw[order]
        keep = np.ones(len(t), bool)
        keep[1:] = np.diff(t) > 0
        t, p, q = t[keep], p[keep], q[keep]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise DataError(f"{where}: non-finite pose")
        norm = np.linalg.norm(q, axis=1)
        if np.any(norm < 1e-9):
            raise DataError(f"{where}: zero quaternion in pose #{int(np.argmax(norm < 1e-9))}")
        q = q / norm[:, None]
        flips = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
        q[1:] *= flips[:, None]
        return cls(t_s=t, pos_m=p, quat_xyzw=q, frame_id=frame_id, child_frame_id=child_frame_id, where=where)

    @classmethod
    def identity(cls) -> PoseTrack:
        """A constant identity pose (a stationary sensor whose frame is the map frame)."""
        return cls(t_s=np.array([-np.inf]), pos_m=np.zeros((1, 3)), quat_xyzw=np.array([[0.0, 0.0, 0.0, 1.0]]),
                   where="identity pose")

    def at(self, t_s: float, *, tolerance_s: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), p (3,)) at ``t_s``: linear in position, normalized-linear in rotation.

        Raises :class:`DataError` if ``t_s`` lies more than ``tolerance_s`` outside the track.
        """
        t = self.t_s
        if len(t) == 1:
            return quat_to_matrix(self.quat_xyzw[0]), self.pos_m[0]
        if t_s < t[0] - tolerance_s or t_s > t[-1] + tolerance_s:
            raise DataError(f"{self.where}: no pose near t = {t_s:.3f} s (poses cover {t[0]:.3f}..{t[-1]:.3f} s)")
        k = int(np.clip(np.searchsorted(t, t_s) - 1, 0, len(t) - 2))
        a = float(np.clip((t_s - t[k]) / (t[k + 1] - t[k]), 0.0, 1.0))
        p = (1 - a) * self.pos_m[k] + a * self.pos_m[k + 1]
        q = (1 - a) * self.quat_xyzw[k] + a * self.quat_xyzw[k + 1]
        return quat_to_matrix(q), p


def transform_points(xyz: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(P, 3) points mapped by ``rot @ p + trans``."""
    return np.asarray(xyz, dtype=np.float64) @ rot.T + trans
