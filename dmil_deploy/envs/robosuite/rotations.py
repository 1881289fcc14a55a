"""Rotation helpers of the Panda experts: quaternions (x, y, z, w; robosuite's convention), the axis-angle log map,
frames built from axes, yaw. numpy only."""

from __future__ import annotations

import numpy as np

DOWN = np.array([0.0, 0.0, -1.0])


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def log_rot(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (angle in [0, pi]) of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if angle > np.pi - 1e-3:  # near pi: the axis from the symmetric part
        axis = np.sqrt(np.clip((np.diag(r) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(axis))
        signs = np.sign(r[i] + r[:, i])
        signs[i] = 1.0
        axis = axis * signs
        return axis / np.linalg.norm(axis) * angle
    vee = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return vee / (2.0 * np.sin(angle)) * angle


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def frame(x_axis: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """Rotation whose columns are x, y = z cross x, z (x is re-orthogonalised against z)."""
    z = z_axis / np.linalg.norm(z_axis)
    x = x_axis - np.dot(x_axis, z) * z
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def yaw_of(r: np.ndarray, axis: int = 0) -> float:
    return float(np.arctan2(r[1, axis], r[0, axis]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Angle wrapped into [-period/2, period/2)."""
    return float((angle + period / 2.0) % period - period / 2.0)


def top_down(closing_yaw: float) -> np.ndarray:
    """Grip-site rotation pointing straight down with the fingers closing along `closing_yaw` (world)."""
    return frame(np.array([np.cos(closing_yaw), np.sin(closing_yaw), 0.0]), DOWN)
