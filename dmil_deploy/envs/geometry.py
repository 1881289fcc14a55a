"""Rotation helpers of the scripted experts of both simulators: quaternions to matrices, the axis-angle (rotation
vector) log map, rotations about an axis, frames built from axes, yaw.

Both simulators' experts were measured with their own math, so where a kitchen helper and a robosuite helper do the
same job with different float operations both are kept, side by side: the kitchen's go through MuJoCo's functions
(quaternions w, x, y, z) and Rodrigues' formula, robosuite's are numpy (quaternions x, y, z, w; robosuite's
convention). MuJoCo is imported where it is used: it picks its GL backend from MUJOCO_GL when first imported, which
the adapters set only when they build an env (the robosuite adapter imports this module before that).
"""

from __future__ import annotations

import numpy as np

DOWN = np.array([0.0, 0.0, -1.0])

# ----------------------------------------------------------------------------------------------- quaternions


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w), normalised here (robosuite)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised here, by MuJoCo (the kitchen's; its diagonal is
    computed otherwise than quat_xyzw_to_mat's)."""
    import mujoco

    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q / np.linalg.norm(q))
    return mat.reshape(3, 3)


# ----------------------------------------------------------------------------------------------- axis-angle


def log_rot(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (angle in [0, pi]) of a rotation matrix (robosuite)."""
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


def rot_vec(rot: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix, by MuJoCo via the quaternion (the
    kitchen's; log_rot's job, other float operations)."""
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).reshape(9))
    if quat[0] < 0:
        quat = -quat
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


# ----------------------------------------------------------------------------------------------- about an axis


def rot_y(angle: float) -> np.ndarray:
    """Rotation of `angle` about y (robosuite)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` about the unit vector `axis` (Rodrigues; the kitchen's, about any axis)."""
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


# ----------------------------------------------------------------------------------------------- frames


def _unit_across(v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The unit vector along `v`'s part across the unit vector `z` (Gram-Schmidt)."""
    across = v - np.dot(v, z) * z
    return across / np.linalg.norm(across)


def frame(x_axis: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """Rotation whose columns are x, y = z cross x, z (x is re-orthogonalised against z)."""
    z = z_axis / np.linalg.norm(z_axis)
    x = _unit_across(x_axis, z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def hand_frame(approach: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """The kitchen's end_effector site rotation whose z (approach) and y (the fingers' closing axis) are these (y is
    re-orthogonalised against z; x = y cross z)."""
    z = approach / np.linalg.norm(approach)
    y = _unit_across(fingers, z)
    return np.column_stack([np.cross(y, z), y, z])


def yaw_of(r: np.ndarray, axis: int = 0) -> float:
    """The heading in the world's xy plane of the rotation's column `axis`."""
    return float(np.arctan2(r[1, axis], r[0, axis]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Angle wrapped into [-period/2, period/2)."""
    return float((angle + period / 2.0) % period - period / 2.0)


def top_down(closing_yaw: float) -> np.ndarray:
    """Grip-site rotation pointing straight down with the fingers closing along `closing_yaw` (world)."""
    return frame(np.array([np.cos(closing_yaw), np.sin(closing_yaw), 0.0]), DOWN)
