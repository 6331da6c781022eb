"""SE(3) helpers. Names say frames: `T_base_camera` maps camera coordinates into base."""

from __future__ import annotations

import numpy as np


def make_transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4×4 homogeneous transform from a rotation (3×3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R, p = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ p)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (N, 3) by T: returns R p + t for each row."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


# Rotation conversions (quaternions wxyz, MuJoCo's convention), used by the env, the
# policy and the metrics; MuJoCo's own routines do the arithmetic.

def quat_to_mat(q: np.ndarray) -> np.ndarray:
    import mujoco

    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector v (axis × angle, rad)."""
    import mujoco

    v = np.asarray(v, dtype=float)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, v / angle, angle)
    return q


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    import mujoco

    v = np.empty(3)
    mujoco.mju_quat2Vel(v, np.asarray(q, dtype=float), 1.0)
    return v


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    return quat_to_rotvec(mat_to_quat(R))


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` (rad) about the unit vector `axis`."""
    return quat_to_mat(rotvec_to_quat(np.asarray(axis, float) * angle))


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion of a rotation by `yaw` (rad) about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
