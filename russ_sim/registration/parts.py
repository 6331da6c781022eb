"""Part-wise registration of an articulated arm: the upper arm and the forearm each rigid,
joined at the elbow.

The template (the CT's skin cloud at rest) knows its anatomy: which points are upper
arm and which forearm (the elbow's station), and where the elbow's centre and axes are.
The observed cloud knows nothing. `register_parts` finds each part's pose in it:

1. ICP of each part's template from the initial pose (the whole arm's registration);
   the part that fits better is the anchor.
2. The other part turns about the elbow: hypotheses of flexion about the elbow's axis and
   rotation about the forearm's axis, through the anchor's elbow, scored by the share of
   the part's points that land on the cloud; ICP from the best of a few distinct basins
   (the forearm is nearly round, so a wrong turn about its axis can land almost as
   well), the one landing best, then with the least residual, kept.
3. Each observed point goes to the part whose placed template is nearest, and each part is
   refined by ICP on its own points.

The tissue over the elbow bends between the parts and fits neither rigidly: the
template's points within `blend` of the elbow take no part in the fits. The fits are
Open3D's point-to-plane ICP; the part logic around them is hand-written, since no
maintained library registers articulated clouds to a labelled template.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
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
    refinements: rounds of labelling and per-part ICP. basins: how many of the search's
    best hypotheses (at least 10° of flexion or 20° of rotation apart) are refined."""

    blend: float = 0.025
    flexion_deg: float = 45.0
    rotation_deg: float = 80.0
    step_deg: float = 5.0
    reach: float = 0.005
    min_fitness: float = 0.3
    refinements: int = 2
    basins: int = 3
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
        if self.basins < 1:
            raise ValueError(f"basins must be >= 1, got {self.basins!r}")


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


LANDED_TIE = 0.03  # landed shares this close count as one: the residual decides between them


def best_fit(scores: list[tuple[float, float]], items: list):
    """The item of the best (landed share, residual): the least residual among those
    landing within LANDED_TIE of the best share."""
    top = max(landed for landed, _ in scores)
    near = [i for i, (landed, _) in enumerate(scores) if landed >= top - LANDED_TIE]
    return items[min(near, key=lambda i: scores[i][1])]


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
    template_normals: np.ndarray | None = None,
    config: PartsConfig = PartsConfig(),
) -> PartsResult:
    """Each part's T_target_template. template (N, 3) with template_parts (N,) (UPPER_ARM
    or FOREARM), joint: the elbow's frame in the template (4×4, see _about_joint);
    target (M, 3): the observed cloud; init: a pose of the whole template in it (4×4).
    viewpoint: where the target was seen from (normals). template_normals (N, 3): with a
    viewpoint, a part's fitness counts only its template points that face the viewpoint
    once placed (a camera sees one side of a part, and a bent part turns more of its
    template away); without, all. A part that lands on too little of the cloud gives
    success False with the reason."""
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
    facing = [None, None]  # per part: the template normals for the fitness's visibility test
    if template_normals is not None and viewpoint is not None:
        nrm = as_points(template_normals, "template_normals")
        if nrm.shape != src.shape:
            raise ValueError(f"template_normals must be {src.shape}, got {nrm.shape}")
        facing = [nrm[(parts == k) & rigid] for k in (UPPER_ARM, FOREARM)]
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
    grid = []
    for th in np.arange(-config.flexion_deg, config.flexion_deg + 1e-9, config.step_deg):
        for ps in np.arange(-config.rotation_deg, config.rotation_deg + 1e-9, config.step_deg):
            rel = _about_joint(joint, th, ps)
            Th = T[anchor] @ (np.linalg.inv(rel) if invert else rel)
            grid.append((_landed(part_pts[other], Th, tree, config.reach), th, ps, Th))
    # the forearm is nearly round: turned about its own axis it lands almost as well, so the
    # best-scoring hypotheses of distinct basins are each refined, and the fit decides
    grid.sort(key=lambda g: -g[0])
    picked = []
    for score, th, ps, Th in grid:
        if all(abs(th - t2) > 10.0 or abs(ps - p2) > 20.0 for _, t2, p2, _ in picked):
            picked.append((score, th, ps, Th))
        if len(picked) == config.basins:
            break
    fits = []
    for _, _, _, Th in picked:
        Tf, rmse, _ = _fit(part_pts[other], cloud, Th, config.icp)
        fits.append((_landed(part_pts[other], Tf, tree, config.reach), rmse, Tf))
    T[other] = best_fit([(landed, rmse) for landed, rmse, _ in fits], fits)[2]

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
        pts = part_pts[k]
        if facing[k] is not None:  # the part's template points that face the camera, placed
            placed = pts @ T[k][:3, :3].T + T[k][:3, 3]
            pts = pts[np.einsum("ij,ij->i", facing[k] @ T[k][:3, :3].T, np.asarray(viewpoint) - placed) > 0]
        fitness[k] = _landed(pts, T[k], cKDTree(own), config.reach) if len(own) and len(pts) else 0.0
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


@lru_cache(maxsize=1)
def ct_elbow() -> tuple[float, np.ndarray]:
    """(station, centre) of the elbow in the shipped CT (elbow_from_ct), read once."""
    from russ_sim.phantom.files import load_ct
    from russ_sim.phantom.geometry import LABELS

    ct = load_ct()
    station, joint = elbow_from_ct(ct.labels, ct.origin, ct.spacing, LABELS["bone"])
    return station, joint[:3, 3].copy()


def elbow_from_ct(labels: np.ndarray, origin: np.ndarray, spacing: float, bone_label: int = 4,
                  axis_fit_m: float = 0.02) -> tuple[float, np.ndarray]:
    """The elbow in the CT (its frame: x along the arm): (station, joint 4×4). The humerus
    is one bone, the forearm two (radius and ulna), and over the joint they overlap: the
    bone's cross-section grows at once where the forearm's bones begin (> 20 % from one
    slice to the next), and splits in two where the humerus ends. The station is the
    middle of that overlap, the joint's centre on the humerus's axis there (its slices'
    centroids over `axis_fit_m` before the overlap, fitted by a line), the axes the CT's
    (x along the forearm, y the flexion axis). Raises ValueError if the CT shows no such
    overlap."""
    from scipy import ndimage

    bone = labels == bone_label
    area = bone.sum(axis=(1, 2)).astype(float)
    grow = [i for i in np.flatnonzero((area[1:] > 1.2 * area[:-1]) & (area[:-1] > 0)) + 1
            if ndimage.label(bone[i])[1] == 1]  # joined to the humerus, not a bone of its own
    if not grow:
        raise ValueError("the CT shows no slice where the forearm's bones join the humerus")
    start = int(grow[0])
    end = next((k for k in range(start, len(bone)) if ndimage.label(bone[k])[1] >= 2), None)
    if end is None:
        raise ValueError("the CT's bones never split in two past the humerus: no forearm found")
    i = 0.5 * (start + end)
    station = float(origin[0] + spacing * i)
    n_fit = max(int(round(axis_fit_m / spacing)), 2)
    rows = np.arange(max(start - n_fit, 0), start)
    rows = rows[area[rows] > 0]
    if len(rows) < 2:
        raise ValueError("the CT shows too little humerus before the elbow to find its axis")
    cy = np.array([ndimage.center_of_mass(bone[r])[0] for r in rows])
    cz = np.array([ndimage.center_of_mass(bone[r])[1] for r in rows])
    jy = np.polyval(np.polyfit(rows, cy, 1), i)
    jz = np.polyval(np.polyfit(rows, cz, 1), i)
    joint = np.eye(4)
    joint[:3, 3] = (station, origin[1] + spacing * jy, origin[2] + spacing * jz)
    return station, joint


@dataclass(frozen=True)
class ArmPose:
    """Where the pipeline believes the arm is, after a registration: the upper arm's and
    the forearm's T_base_ct (each rigid) and the elbow between them (CT frame), with the
    tissue over it bent in between. A rest CT point p maps to

        q = T_upper · (J + R(w)·(p − J) + w·δ(p)),   w = smoothstep over ±blend about the station,

    R(w) = R_y(−w·θ)·R_x(w·ψ) with (θ, ψ) the forearm's angles against the upper arm
    (joint_angles), δ(p) the part of T_upper⁻¹·T_fore that those angles leave out: the map
    is T_upper on the upper arm and exactly T_fore on the forearm, smooth between. A rigid
    arm is ArmPose(T, T, ...)."""

    T_upper: np.ndarray
    T_fore: np.ndarray
    station: float
    centre: np.ndarray
    blend: float = 0.025

    @classmethod
    def rigid(cls, T: np.ndarray, station: float, centre: np.ndarray, blend: float = 0.025) -> "ArmPose":
        T = np.asarray(T, float)
        return cls(T.copy(), T.copy(), station, np.asarray(centre, float), blend)

    @property
    def relative(self) -> np.ndarray:
        return np.linalg.inv(self.T_upper) @ self.T_fore

    @property
    def angles_deg(self) -> tuple[float, float]:
        joint = np.eye(4)
        joint[:3, 3] = self.centre
        return joint_angles(self.T_upper, self.T_fore, joint)

    def weight(self, x: np.ndarray) -> np.ndarray:
        t = np.clip((np.asarray(x, float) - self.station + self.blend) / (2 * self.blend), 0.0, 1.0)
        return t * t * (3.0 - 2.0 * t)

    def _turn(self, w: np.ndarray) -> np.ndarray:
        """(N, 3, 3) R(w)·C(w): the angles' rotation, with the rest of the relative
        rotation C = R(1)ᵀ·R_rel scaled by w as a rotation vector."""
        from scipy.spatial.transform import Rotation

        th, ps = np.radians(self.angles_deg)
        w = np.atleast_1d(np.asarray(w, float))
        R = Rotation.from_euler("y", -w[:, None] * th).as_matrix() @ Rotation.from_euler("x", w[:, None] * ps).as_matrix()
        R1 = Rotation.from_euler("y", -th).as_matrix() @ Rotation.from_euler("x", ps).as_matrix()
        rest = Rotation.from_matrix(R1.T @ self.relative[:3, :3]).as_rotvec()
        return R @ Rotation.from_rotvec(w[:, None] * rest[None, :]).as_matrix()

    def points(self, p_ct: np.ndarray) -> np.ndarray:
        """Rest CT points (N, 3) → where the pipeline believes they are in {b}."""
        p = np.atleast_2d(np.asarray(p_ct, float))
        w = self.weight(p[:, 0])
        J = self.centre
        rel = self.relative
        # at w = 1: R(1)·C(1) = R_rel, and J + R_rel·(p − J) + δ(p) = R_rel·p + t_rel
        delta = rel[:3, 3] - J + rel[:3, :3] @ J
        local = J + np.einsum("nij,nj->ni", self._turn(w), p - J) + w[:, None] * delta
        return local @ self.T_upper[:3, :3].T + self.T_upper[:3, 3]

    def rotations(self, p_ct: np.ndarray, R_ct: np.ndarray) -> np.ndarray:
        """Rest CT orientations (N, 3, 3) at rest points (N, 3) → believed in {b}."""
        w = self.weight(np.atleast_2d(p_ct)[:, 0])
        return np.einsum("ij,njk,nkl->nil", self.T_upper[:3, :3], self._turn(w), R_ct)

    def poses(self, T_ct: np.ndarray) -> np.ndarray:
        """Rest CT poses (N, 4, 4) → believed in {b}."""
        T_ct = np.asarray(T_ct, float).reshape(-1, 4, 4)
        out = np.tile(np.eye(4), (len(T_ct), 1, 1))
        out[:, :3, 3] = self.points(T_ct[:, :3, 3])
        out[:, :3, :3] = self.rotations(T_ct[:, :3, 3], T_ct[:, :3, :3])
        return out

    def rest_poses(self, T_base: np.ndarray, iterations: int = 30) -> np.ndarray:
        """The inverse of `poses`: believed {b} poses (N, 4, 4) → rest CT poses (a fixed
        point from the upper arm's inverse; the map is a near-rigid bend, so it contracts)."""
        T_base = np.asarray(T_base, float).reshape(-1, 4, 4)
        inv_up = np.linalg.inv(self.T_upper)
        q = T_base[:, :3, 3]
        p = q @ inv_up[:3, :3].T + inv_up[:3, 3]
        for _ in range(iterations):
            err = q - self.points(p)
            p = p + err @ inv_up[:3, :3].T
            if np.abs(err).max() < 1e-12:
                break
        w = self.weight(p[:, 0])
        out = np.tile(np.eye(4), (len(T_base), 1, 1))
        out[:, :3, 3] = p
        out[:, :3, :3] = np.einsum("nji,jk,nkl->nil", self._turn(w), inv_up[:3, :3], T_base[:, :3, :3])
        return out
