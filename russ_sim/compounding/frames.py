"""Tracked B-mode frames: an image with its pose (Eq. 1) and the pixel→probe map (Eq. 2)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from russ_sim.sensors.ultrasound import UltrasoundConfig


class TrackedFrame(NamedTuple):
    time: float  # s, sim time
    image: np.ndarray  # (H, W) uint8, possibly downsampled (see `stride`)
    vessel: np.ndarray | None  # (H, W) bool vessel mask (network or ground truth), same grid
    T_base_probe: np.ndarray  # (4, 4) probe pose {p} → {b} from forward kinematics (Eq. 1)
    sweep: int  # 0 before the first move, 1 after it, …
    stride: int = 1  # image pixels per stored pixel (both axes)


def pixel_to_probe(u: np.ndarray, v: np.ndarray, config: UltrasoundConfig = UltrasoundConfig()) -> np.ndarray:
    """Eq. 2: image column u, row v (full-resolution pixels) → points (N, 3) in {p}."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    y = -(config.aperture / config.width) * u + config.aperture / 2
    z = (config.depth / config.height) * v + config.eps0
    return np.stack([np.zeros_like(y), y, z], axis=-1)


def frame_points(frame: TrackedFrame, config: UltrasoundConfig = UltrasoundConfig(),
                 T_target_base: np.ndarray | None = None) -> np.ndarray:
    """Every stored pixel of `frame` as a point (H, W, 3) in {b}, or in the frame that
    `T_target_base` maps {b} into."""
    H, W = frame.image.shape
    s = frame.stride
    vv, uu = np.meshgrid(np.arange(H) * s + (s - 1) / 2, np.arange(W) * s + (s - 1) / 2, indexing="ij")
    p = pixel_to_probe(uu, vv, config)
    T = frame.T_base_probe if T_target_base is None else T_target_base @ frame.T_base_probe
    return p @ T[:3, :3].T + T[:3, 3]


def vessel_centroid_px(mask: np.ndarray, stride: int = 1) -> np.ndarray | None:
    """(u, v) full-resolution pixel centroid of a vessel mask; None when empty."""
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return None
    return np.array([cols.mean() * stride + (stride - 1) / 2, rows.mean() * stride + (stride - 1) / 2])
