"""Probe orientations that do not come from a planned trajectory."""

from __future__ import annotations

import mujoco
import numpy as np


def probe_down_quat(R_phantom: np.ndarray) -> np.ndarray:
    """Probe pointing down (z_p = −z_b), image plane across the arm: x_p along the arm."""
    x_p = R_phantom[:, 0]
    z_p = np.array([0.0, 0.0, -1.0])
    y_p = np.cross(z_p, x_p)
    R = np.column_stack([x_p, y_p, z_p])
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    return quat
