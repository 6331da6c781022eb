"""Compiled depth model of the RGB-D camera: one pass instead of ~10 NumPy temporaries."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def depth_model(true_depth, fov_mask, normals, sigma_1m, quantum, z_min, z_max, edge_threshold, out):
    """out = quantised(z + σ(z)·n) where valid, 0 elsewhere (FoV, range, depth edges).

    normals: standard normal draws of the frame (same shape), or an empty array for no noise.
    """
    H, W = true_depth.shape
    noisy = normals.shape[0] > 0
    for v in range(H):
        for u in range(W):
            z = true_depth[v, u]
            ok = fov_mask[v, u] and z_min <= z <= z_max
            if ok and edge_threshold > 0:
                jump = 0.0
                if v > 0:
                    jump = max(jump, abs(z - true_depth[v - 1, u]))
                if v < H - 1:
                    jump = max(jump, abs(z - true_depth[v + 1, u]))
                if u > 0:
                    jump = max(jump, abs(z - true_depth[v, u - 1]))
                if u < W - 1:
                    jump = max(jump, abs(z - true_depth[v, u + 1]))
                ok = jump <= edge_threshold
            if not ok:
                out[v, u] = 0.0
                continue
            if noisy:
                z = z + normals[v, u] * sigma_1m * z * z
            if quantum > 0:
                z = np.floor(z / quantum + 0.5) * quantum
            out[v, u] = z


@njit(cache=True)
def add_rgb_noise(rgb, noise, out):
    """out = clip(rgb + noise, 0, 255) for uint8 rgb and int16 noise."""
    flat_in = rgb.reshape(-1)
    flat_n = noise.reshape(-1)
    flat_out = out.reshape(-1)
    for i in range(flat_in.shape[0]):
        v = np.int16(flat_in[i]) + flat_n[i]
        flat_out[i] = np.uint8(min(max(v, 0), 255))
