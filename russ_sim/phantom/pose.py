"""Where the phantom is in the MuJoCo scene (ground truth) and true points on its skin."""

from __future__ import annotations

import mujoco
import numpy as np

from russ_sim.phantom.geometry import ArmPhantom


def phantom_pose(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(R, p) of the phantom frame in the base frame (from MuJoCo: ground truth)."""
    bid = model.body("phantom").id
    return data.xmat[bid].reshape(3, 3).copy(), data.xpos[bid].copy()


def skin_point(phantom: ArmPhantom, R_ph: np.ndarray, p_ph: np.ndarray, x: float, y: float) -> np.ndarray:
    """The true skin point above phantom (x, y), in the base frame of the phantom pose (R_ph, p_ph)."""
    return R_ph @ np.array([x, y, phantom.top_height(x, y)[0, 0]]) + p_ph
