"""Point clouds for registration: the CT template (Sec. III-A) and the live camera cloud (Sec. III-C).

CT template: uniform (Poisson-disk) samples of the phantom's skin and artery meshes, in
the CT frame — the phantom frame {ph} (the "CT" is a label volume of the phantom file).
Camera cloud: depth pixels inside the arm mask's bounding box, back-projected and moved
into {b} with the hand–eye estimate; the support plane (board / table) and everything
under it is removed by a seeded RANSAC plane fit (`ransac.fit_plane`) to the support layer, points higher than a
bound above it (the robot's arm) by a height filter; then voxel downsampling.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np
import open3d as o3d

from russ_sim.phantom.files import artery_mesh_path, skin_mesh_path
from russ_sim.registration.ransac import PLANE_SEED, fit_plane
from russ_sim.sensors.camera import depth_to_points
from russ_sim.transforms import apply


class TemplateCloud(NamedTuple):
    points: np.ndarray  # (N, 3) m, CT frame {ph}
    normals: np.ndarray  # (N, 3) outward unit normals


def _poisson_disk(path: str, n_points: int, seed: int) -> TemplateCloud:
    import trimesh

    tm = trimesh.load(path)
    if len(tm.faces) == 0:
        raise ValueError(f"{path}: no triangles could be read")
    tm.fix_normals()  # outward, consistent winding whatever the file's (the artery tube's is not)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(tm.vertices), o3d.utility.Vector3iVector(tm.faces))
    mesh.compute_triangle_normals()
    o3d.utility.random.seed(seed)
    pcd = mesh.sample_points_poisson_disk(n_points, init_factor=5, use_triangle_normal=True)
    return TemplateCloud(np.asarray(pcd.points).copy(), np.asarray(pcd.normals).copy())


@lru_cache(maxsize=4)
def skin_template(n_points: int = 12000, min_height: float = 0.003, seed: int = 0) -> TemplateCloud:
    """P_ct: Poisson-disk samples of the skin mesh, without the flat bottom that rests on
    the board below `min_height` (m) — no camera can see it (ours). Cached; read-only."""
    if n_points < 100:
        raise ValueError(f"n_points must be >= 100, got {n_points}")
    cloud = _poisson_disk(str(skin_mesh_path()), n_points, seed)
    keep = cloud.points[:, 2] > min_height
    out = TemplateCloud(cloud.points[keep], cloud.normals[keep])
    for a in out:
        a.setflags(write=False)
    return out


@lru_cache(maxsize=4)
def artery_template(n_points: int = 6000, seed: int = 0) -> TemplateCloud:
    """P_ct^art: Poisson-disk samples of the artery lumen surface, CT frame. Cached; read-only."""
    if n_points < 100:
        raise ValueError(f"n_points must be >= 100, got {n_points}")
    out = _poisson_disk(str(artery_mesh_path()), n_points, seed)
    for a in out:
        a.setflags(write=False)
    return out


@dataclass(frozen=True)
class CameraCloudConfig:
    """How a camera frame becomes P_c. Lengths in metres.

    bbox_margin: pixels added around the mask's bounding box.
    plane_threshold: RANSAC inlier distance of the support plane (fitted to the support
        layer of the height histogram); points less than `plane_clearance` above the
        plane (or under it) are removed.
    max_height: height filter, points higher than this above the support plane go (the
        arm is < 0.1 m high; the robot above it is not the arm).
    voxel: downsampling of the result (0 keeps every point).
    """

    bbox_margin: int = 4
    plane_threshold: float = 0.0025
    plane_clearance: float = 0.006
    plane_iterations: int = 300
    max_height: float = 0.11
    voxel: float = 0.002
    min_points: int = 50
    seed: int = PLANE_SEED  # of the plane fit's samples (the fit is a pure function of the frame)

    def __post_init__(self) -> None:
        if self.plane_iterations < 1:
            raise ValueError(f"plane_iterations must be >= 1, got {self.plane_iterations!r}")
        for name in ("plane_threshold", "plane_clearance", "max_height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 m, got {getattr(self, name)!r}")
        if self.voxel < 0 or self.bbox_margin < 0:
            raise ValueError("voxel and bbox_margin must be >= 0")


class CameraCloud(NamedTuple):
    points: np.ndarray  # (N, 3) m, base frame {b}
    plane: np.ndarray  # (4,) support plane a x + b y + c z + d = 0 in {b}, unit normal up
    n_bbox: int  # valid depth pixels in the bounding box
    viewpoint: np.ndarray  # (3,) camera centre in {b} (from the hand–eye estimate)


def _support_plane(points: np.ndarray, config: CameraCloudConfig, max_tilt_deg: float = 2.0) -> np.ndarray:
    """The support plane (board or table) under the arm, unit normal up.

    The table is horizontal in {b}, so the support shows as a sharp peak in the histogram
    of point heights; the arm's surface spreads over ~90 mm and makes none. Of the peaks
    within 30 mm of the lowest dense layer (≥ 2 % of the points in 2 mm), the highest is taken (the phantom's board on the
    table, when both are in the box). A seeded RANSAC plane fitted to the points of
    that layer gives its exact tilt; a fit tilted more than `max_tilt_deg` (too few
    support points: the arm's flank won) falls back to the horizontal plane of the layer.
    """
    z = points[:, 2]
    # the lowest dense layer: sparse points below it (the table's far edge, the floor
    # seen past it, flying pixels) are not support — a percentile would land among them
    fine = np.arange(z.min(), z.max() + 0.004, 0.002)
    dense = np.flatnonzero(np.histogram(z, fine)[0] >= 0.02 * len(z))
    lo = float(fine[dense[0]]) if len(dense) else float(np.percentile(z, 0.5))
    edges = np.arange(lo - 0.004, lo + 0.034, 0.002)
    counts, _ = np.histogram(z, edges)
    strong = np.flatnonzero(counts >= 0.3 * counts.max())
    layer = 0.5 * (edges[strong[-1]] + edges[strong[-1] + 1])
    near = points[np.abs(z - layer) < 2 * config.plane_threshold]
    plane = np.array([0.0, 0.0, 1.0, -layer])
    if len(near) >= 3:
        try:
            fit, _ = fit_plane(near, config.plane_threshold, config.plane_iterations, config.seed)
        except ValueError:  # a collinear layer (one scan line): no tilt to measure
            return plane
        fit = fit if fit[2] > 0 else -fit
        if fit[2] >= np.cos(np.radians(max_tilt_deg)):
            plane = fit
    return plane


REGISTRATION_FRAMES = 5  # depth frames averaged into one cloud for registration


def average_depth(depths) -> np.ndarray:
    """Mean of depth frames (m) of a still scene; 0 where any frame is invalid.

    The camera's random error is independent from frame to frame, so N frames cut it by
    √N. The roll about the arm's long axis is the weakly constrained degree of freedom
    of the CT registration: over one frame it errs by 0.31° on average (0.55° max),
    over five by 0.06° (0.19°) — measured on the twin (rig seed 5, six draws)."""
    depths = [np.asarray(d, dtype=np.float32) for d in depths]
    if not depths:
        raise ValueError("average_depth needs at least one depth frame")
    shape = depths[0].shape
    if len(shape) != 2 or any(d.shape != shape for d in depths):
        raise ValueError(f"depth frames must be 2-D and of one shape, got {[d.shape for d in depths]}")
    if len(depths) == 1:
        return depths[0]
    stack = np.stack(depths)
    valid = np.all(stack > 0, axis=0)
    return np.where(valid, stack.mean(axis=0), np.float32(0)).astype(np.float32)


def camera_cloud(
    depth: np.ndarray,
    K: np.ndarray,
    arm_mask: np.ndarray,
    T_base_camera: np.ndarray,
    config: CameraCloudConfig = CameraCloudConfig(),
) -> CameraCloud:
    """P_c in {b} from one depth frame and a boolean arm mask (Sec. III-C).

    T_base_camera is the hand–eye estimate; the table must be horizontal in it.
    Raises ValueError when the mask is empty or too few points remain.
    """
    depth = np.asarray(depth)
    arm_mask = np.asarray(arm_mask)
    if depth.ndim != 2 or arm_mask.shape != depth.shape:
        raise ValueError(f"depth must be (H, W) and arm_mask the same shape, got {depth.shape} and {arm_mask.shape}")
    if arm_mask.dtype != bool:
        raise ValueError(f"arm_mask must be boolean, got {arm_mask.dtype}")
    rows, cols = np.nonzero(arm_mask)
    if rows.size == 0:
        raise ValueError("arm_mask has no pixels: the arm is not in view (or the segmenter found nothing)")
    m = config.bbox_margin
    box = np.zeros_like(arm_mask)
    box[max(rows.min() - m, 0):rows.max() + m + 1, max(cols.min() - m, 0):cols.max() + m + 1] = True
    pts = apply(T_base_camera, depth_to_points(depth, K, box))
    if len(pts) < config.min_points:
        raise ValueError(f"only {len(pts)} valid depth pixels in the arm's bounding box; need {config.min_points}")
    plane = _support_plane(pts, config)
    height = pts @ plane[:3] + plane[3]
    above = height > config.plane_clearance
    keep = above & (height < config.max_height)
    out = pts[keep]
    if config.voxel > 0 and len(out):
        out = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(out)).voxel_down_sample(config.voxel).points)
    if len(out) < config.min_points:
        raise ValueError(f"only {len(out)} points left after removing the table and the robot; need {config.min_points}")
    return CameraCloud(out, plane, len(pts), T_base_camera[:3, 3].copy())


def rays_on_depth_plane(pixels_px: np.ndarray, polygon_px: np.ndarray, depth: np.ndarray, K: np.ndarray, what: str,
                        min_pixels: int, threshold: float, iterations: int, seed: int = PLANE_SEED) -> np.ndarray:
    """Where the camera rays through `pixels_px` (N, 2) meet the plane fitted (seeded
    RANSAC, `ransac.fit_plane`) to the valid depth pixels inside the integer polygon
    `polygon_px`: points (N, 3) in {c}. Sub-pixel corners get the plane's depth, not one
    noisy pixel's."""
    mask = np.zeros(depth.shape, dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.asarray(polygon_px, dtype=np.int32), 1)
    pts = depth_to_points(depth, K, mask > 0)
    if len(pts) < min_pixels:
        raise ValueError(f"only {len(pts)} valid depth pixels on the {what}; need {min_pixels}")
    plane, _ = fit_plane(pts, threshold, iterations, seed)
    n, d = plane[:3], float(plane[3])
    px = np.atleast_2d(np.asarray(pixels_px, dtype=np.float64))
    rays = np.column_stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(px))])
    return rays * (-d / (rays @ n))[:, None]
