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
