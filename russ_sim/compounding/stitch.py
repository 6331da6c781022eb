"""Joining the sweeps before and after a phantom move (paper Eq. 8–9) and the metrics
of the joint against ground truth."""

from __future__ import annotations

import numpy as np

from russ_sim.compounding.frames import pixel_to_probe
from russ_sim.sensors.ultrasound import UltrasoundConfig
from russ_sim.transforms import invert

STITCH_METHODS = ("none", "registration", "fine")


def registration_poses(T_before: list[np.ndarray], T_mc: np.ndarray) -> list[np.ndarray]:
    """First-sweep probe poses carried into the after-move placement by T_mc."""
    return [T_mc @ T for T in T_before]


def fine_adjustment(T_before: list[np.ndarray], T_mc: np.ndarray, T_last_before: np.ndarray,
                    T_first_after: np.ndarray, centroid_before_px: np.ndarray | None,
                    centroid_after_px: np.ndarray | None,
                    config: UltrasoundConfig = UltrasoundConfig()) -> list[np.ndarray]:
    """Eq. 8 then Eq. 9.

    Eq. 8 (our reading of the paper's composition): the robot resumed at the break point,
    so the last frame before the move and the first after it image the same slice; the
    residual ΔT = T_fi_af · (T_mc · T_la_be)⁻¹ of the registration at the junction is
    applied to every first-sweep pose: T'_be(i) = ΔT · T_mc · T_be(i).
    Eq. 9: the remaining in-plane offset is the shift of the vessel centroid between those
    two frames, P''_be(i) = P'_be(i) + R^b_us (P^c_af − P^c_be), R^b_us the orientation of
    the first after-move frame. Without both centroids Eq. 9 is skipped.
    """
    delta = T_first_after @ invert(T_mc @ T_last_before)
    out = [delta @ T_mc @ T for T in T_before]
    if centroid_before_px is not None and centroid_after_px is not None:
        d_probe = pixel_to_probe(*centroid_after_px, config) - pixel_to_probe(*centroid_before_px, config)
        shift = T_first_after[:3, :3] @ d_probe
        for T in out:
            T[:3, 3] += shift
    return out


def vessel_points(T_base_probe: list[np.ndarray], centroids_px: list[np.ndarray | None],
                  config: UltrasoundConfig = UltrasoundConfig()) -> np.ndarray:
    """3-D vessel centroids (N, 3) in {b} of the frames that have one (NaN rows otherwise)."""
    out = np.full((len(T_base_probe), 3), np.nan)
    for i, (T, c) in enumerate(zip(T_base_probe, centroids_px)):
        if c is not None:
            out[i] = T[:3, :3] @ pixel_to_probe(*c, config) + T[:3, 3]
    return out


def offsets_from_centerline(points: np.ndarray, centerline: np.ndarray) -> np.ndarray:
    """Vector (N, 3) from the nearest point of a densely sampled centerline polyline to each
    point (NaN rows stay NaN): the placement error of reconstructed vessel centroids."""
    out = np.full_like(points, np.nan)
    ok = np.all(np.isfinite(points), axis=1)
    if ok.any():
        d = np.linalg.norm(points[ok, None, :] - centerline[None, :, :], axis=2)
        out[ok] = points[ok] - centerline[np.argmin(d, axis=1)]
    return out


def junction_gap(offsets_before_tail: np.ndarray, offsets_after_head: np.ndarray) -> float:
    """Discontinuity of the reconstructed vessel at the junction (m): the difference of the
    mean placement errors of the last frames before and the first frames after the move."""
    a = offsets_before_tail[np.all(np.isfinite(offsets_before_tail), axis=1)]
    b = offsets_after_head[np.all(np.isfinite(offsets_after_head), axis=1)]
    if len(a) == 0 or len(b) == 0:
        return float("nan")
    return float(np.linalg.norm(a.mean(axis=0) - b.mean(axis=0)))
