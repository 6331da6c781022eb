"""Part-wise registration of an articulated arm: the upper arm and the forearm each rigid,
joined at the elbow.

The template (the CT's skin cloud at rest) knows its anatomy: which points are upper
arm and which forearm (the elbow's station), and where the elbow's centre and axes are.
The observed cloud knows nothing. `register_parts` finds each part's pose in it:

1. ICP of each part's template from the initial pose (the whole arm's registration);
   the part that fits better is the anchor.
2. The other part turns about the elbow: hypotheses of flexion about the elbow's axis and
   rotation about the forearm's axis, through the anchor's elbow, scored by the share of
   the part's points that land on the cloud; ICP from the best.
3. Each observed point goes to the part whose placed template is nearest, and each part is
   refined by ICP on its own points.

The tissue over the elbow bends between the parts and fits neither rigidly: the
template's points within `blend` of the elbow take no part in the fits. The fits are
Open3D's point-to-plane ICP; the part logic around them is hand-written, since no
maintained library registers articulated clouds to a labelled template.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from russ_sim.registration.align import RegistrationConfig, _plane_residual, as_points, estimate_normals, icp, to_cloud

UPPER_ARM, FOREARM = 0, 1


@dataclass(frozen=True)
class PartsConfig:
    """blend: half-width (m) about the elbow left out of the fits. flexion_deg /
    rotation_deg: the search's half-ranges about the anchor's pose, stepped by step_deg.
    reach: a placed template point within this of the cloud counts as landed (m), and an
    observed point farther than it from both parts is left unlabelled (-1).
    min_fitness: each part's final fitness (landed share of its template) must reach it.
    refinements: rounds of labelling and per-part ICP."""

    blend: float = 0.025
    flexion_deg: float = 45.0
    rotation_deg: float = 80.0
    step_deg: float = 5.0
    reach: float = 0.005
    min_fitness: float = 0.3
    refinements: int = 2
    icp: RegistrationConfig = RegistrationConfig()

    def __post_init__(self) -> None:
        for name in ("blend", "reach", "step_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("flexion_deg", "rotation_deg"):
            if not 0 <= getattr(self, name) <= 180:
                raise ValueError(f"{name} must be in [0, 180] degrees, got {getattr(self, name)!r}")
        if not 0 <= self.min_fitness <= 1:
            raise ValueError(f"min_fitness must be in [0, 1], got {self.min_fitness!r}")
        if self.refinements < 0:
            raise ValueError(f"refinements must be >= 0, got {self.refinements!r}")


class PartsResult(NamedTuple):
    T: np.ndarray  # (2, 4, 4): T_target_template of the upper arm and the forearm
    labels: np.ndarray  # (M,) part of each observed point (UPPER_ARM, FOREARM; -1: neither)
    fitness: np.ndarray  # (2,) landed share of each part's template
    rmse: np.ndarray  # (2,) m, point-to-plane residual of each part
    anchor: int  # the part the search turned the other about
    flexion_deg: float  # the forearm's pose against the upper arm's, about the elbow's axis
    rotation_deg: float  # ... and about the forearm's axis
    success: bool
    reason: str


def _about_joint(joint: np.ndarray, flexion_deg: float, rotation_deg: float) -> np.ndarray:
    """4×4 in the template frame: rotation R_y(−flexion)·R_x(rotation) in the joint's frame
    (joint: 4×4, origin the elbow's centre, x the forearm's axis, y the flexion axis)."""
    th, ps = np.radians(flexion_deg), np.radians(rotation_deg)
    cy, sy, cx, sx = np.cos(-th), np.sin(-th), np.cos(ps), np.sin(ps)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    local = np.eye(4)
    local[:3, :3] = Ry @ Rx
    return joint @ local @ np.linalg.inv(joint)


def joint_angles(T_upper: np.ndarray, T_fore: np.ndarray, joint: np.ndarray) -> tuple[float, float]:
    """(flexion, rotation) in degrees of the forearm's pose against the upper arm's,
    read from T_upper⁻¹·T_fore = joint·R_y(−flexion)·R_x(rotation)·joint⁻¹ (exact when the
    relative pose has that form; otherwise the angles its first column and second row give)."""
    rel = np.linalg.inv(joint) @ np.linalg.inv(T_upper) @ T_fore @ joint
    R = rel[:3, :3]  # R_y(−θ)·R_x(ψ) = [[cθ, −sθ·sψ, −sθ·cψ], [0, cψ, −sψ], [sθ, cθ·sψ, cθ·cψ]]
    return float(np.degrees(np.arctan2(R[2, 0], R[0, 0]))), float(np.degrees(np.arctan2(-R[1, 2], R[1, 1])))


def _landed(points: np.ndarray, T: np.ndarray, tree: cKDTree, reach: float) -> float:
    d, _ = tree.query(points @ T[:3, :3].T + T[:3, 3], distance_upper_bound=reach)
    return float(np.mean(np.isfinite(d)))


def _fit(part_pts: np.ndarray, target: o3d.geometry.PointCloud, init: np.ndarray, config: RegistrationConfig):
    T, rmse, fitness, _ = icp(to_cloud(part_pts), target, init, config)
    return T, rmse, fitness


def register_parts(
    template: np.ndarray,
    template_parts: np.ndarray,
    joint: np.ndarray,
    target: np.ndarray,
    init: np.ndarray,
    *,
    viewpoint: np.ndarray | None = None,
    config: PartsConfig = PartsConfig(),
) -> PartsResult:
    """Each part's T_target_template. template (N, 3) with template_parts (N,) (UPPER_ARM
    or FOREARM), joint: the elbow's frame in the template (4×4, see _about_joint);
    target (M, 3): the observed cloud; init: a pose of the whole template in it (4×4).
    viewpoint: where the target was seen from (normals). A part that lands on too little
    of the cloud gives success False with the reason."""
    src = as_points(template, "template")
    tgt = as_points(target, "target")
    parts = np.asarray(template_parts)
    if parts.shape != (len(src),) or not np.isin(parts, (UPPER_ARM, FOREARM)).all():
        raise ValueError(f"template_parts must be ({len(src)},) of {UPPER_ARM} (upper arm) or {FOREARM} (forearm)")
    for name, m in (("joint", joint), ("init", init)):
        m = np.asarray(m, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"{name} must be a finite 4x4 transform, got shape {m.shape}")
    joint, init = np.asarray(joint, dtype=float), np.asarray(init, dtype=float)
    # the elbow's station along the forearm's axis: points within `blend` of it bend, not fit
    along = (src - joint[:3, 3]) @ joint[:3, 0]
    rigid = np.abs(along) > config.blend
    part_pts = [src[(parts == k) & rigid] for k in (UPPER_ARM, FOREARM)]
    for k, name in ((UPPER_ARM, "upper arm"), (FOREARM, "forearm")):
        if len(part_pts[k]) < 100:
            raise ValueError(f"the template's {name} has {len(part_pts[k])} points outside the elbow's blend; need >= 100")
    cloud = to_cloud(tgt)
    estimate_normals(cloud, config.icp.normal_radius, viewpoint)
    tree = cKDTree(tgt)

    fits = [_fit(part_pts[k], cloud, init, config.icp) for k in (UPPER_ARM, FOREARM)]
    landed = [_landed(part_pts[k], fits[k][0], tree, config.reach) for k in (UPPER_ARM, FOREARM)]
    anchor = int(np.argmax(landed))
    other = 1 - anchor
    T = [None, None]
    T[anchor] = fits[anchor][0]

    # the other part about the anchor's elbow: T_other = T_anchor · about(joint, ±θ, ±ψ)
    invert = other == UPPER_ARM  # the upper arm turns by the inverse
    best, best_score = None, -1.0
    for th in np.arange(-config.flexion_deg, config.flexion_deg + 1e-9, config.step_deg):
        for ps in np.arange(-config.rotation_deg, config.rotation_deg + 1e-9, config.step_deg):
            rel = _about_joint(joint, th, ps)
            Th = T[anchor] @ (np.linalg.inv(rel) if invert else rel)
            score = _landed(part_pts[other], Th, tree, config.reach)
            if score > best_score:
                best, best_score = Th, score
    T[other] = _fit(part_pts[other], cloud, best, config.icp)[0]

    labels = np.full(len(tgt), -1)
    for i in range(config.refinements + 1):
        dist = []
        for k in (UPPER_ARM, FOREARM):  # nearest placed template point of each part (the blend included)
            placed = src[parts == k] @ T[k][:3, :3].T + T[k][:3, 3]
            dist.append(cKDTree(placed).query(tgt)[0])
        dist = np.stack(dist)
        labels = np.where(dist.min(axis=0) <= config.reach, np.argmin(dist, axis=0), -1)
        if i == config.refinements:
            break
        for k in (UPPER_ARM, FOREARM):
            own = tgt[labels == k]
            if len(own) >= 100:
                sub = to_cloud(own)
                estimate_normals(sub, config.icp.normal_radius, viewpoint)
                T[k] = _fit(part_pts[k], sub, T[k], config.icp)[0]

    fitness, rmse = np.zeros(2), np.zeros(2)
    for k in (UPPER_ARM, FOREARM):
        own = tgt[labels == k]
        fitness[k] = _landed(part_pts[k], T[k], cKDTree(own), config.reach) if len(own) else 0.0
        if len(own) >= 100:  # the residual of the returned pose (no further fit)
            sub = to_cloud(own)
            estimate_normals(sub, config.icp.normal_radius, viewpoint)
            rmse[k] = _plane_residual(part_pts[k], own, np.asarray(sub.normals), T[k], config.icp.icp_distances[-1],
                                      cKDTree(own))[0]
        else:
            rmse[k] = np.inf
    flex, rot = joint_angles(T[UPPER_ARM], T[FOREARM], joint)
    low = [name for k, name in ((UPPER_ARM, "upper arm"), (FOREARM, "forearm")) if fitness[k] < config.min_fitness]
    reason = "" if not low else (", ".join(low) + f" landed on less than {config.min_fitness:.0%} of the cloud")
    return PartsResult(np.stack(T), labels, fitness, rmse, anchor, flex, rot, not low, reason)
