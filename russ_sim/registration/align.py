"""Rigid registration of two point clouds: persistent multiscale FPFH + RANSAC, then ICP.

Sec. III-A of the paper: the same descriptor (FPFH) at 0.5, 1.0 and 1.5 × a base radius;
points whose descriptor is far from the mean descriptor at every scale are "persistent"
(Rusu 2008, the rule of PCL's MultiscaleFeaturePersistence); only those are
matched, pairs are checked for geometric consistency (edge lengths), RANSAC proposes
transforms and ICP refines them. Open3D does the point-cloud work (normals, FPFH, ICP);
the persistence rule is written here because Open3D has none, and the RANSAC
(`ransac.match_features`) because Open3D's is not repeatable.

Success is judged by what catches a wrong answer: the overlap (fitness), the residual
against the level of a correct registration (`clean_rmse`), and the score margin over
the best pose elsewhere along the source's principal axis (a cropped arm can slide
along it); a failure carries its kind (`failure`) and reason.

A near-cylindrical arm has symmetric false optima (180° flips, rolls about its axis), so
several RANSAC hypotheses are refined and the one with the lowest ICP error wins; an
optional prior rejects hypotheses that tilt the vertical (the arm lies on the table).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from russ_sim.registration.ransac import match_features

_reg = o3d.pipelines.registration
MIN_POINTS = 30  # fewer points cannot carry FPFH neighbourhoods or a meaningful ICP


@dataclass(frozen=True)
class RegistrationConfig:
    """Parameters of `register_clouds`. Lengths in metres.

    voxel: downsampling for the global stage (features, RANSAC).
    feature_radius: base FPFH radius; scales multiply it (the paper: 0.5, 1.0, 1.5).
    persistence_alpha: a point is unique at a scale if its L1 distance to the mean
        feature exceeds alpha × the RMS distance (PCL's rule; PCL's example uses 1.3).
    edge_consistency: pairs of matches must keep their mutual distances within this
        ratio (Open3D's edge-length checker; the paper's "consistency threshold").
    ransac_iterations / ransac_hypotheses: minimal samples the (seeded) RANSAC draws and
        the number of distinct hypotheses it passes on to ICP (the best ICP score wins).
    icp_distances: max correspondence distance of each ICP stage (coarse → fine).
    icp_iterations: max iterations per stage; icp_relative: relative change that stops it.
    max_tilt_deg: if set, reject hypotheses whose rotation moves +z more than this.
    upright_search: with max_tilt_deg set, also propose the upright hypotheses of
        `upright_hypotheses` (footprint axes, both flips, shifts of `upright_step` along
        the axis) — the prior that the arm lies on the table.
    ransac_hypotheses may be 0 (upright hypotheses only).
    min_fitness / max_rmse: a result below fitness or above rmse is a failure.
    clean_rmse / max_rmse_ratio: if clean_rmse is set (the residual a correct registration
        of an unoccluded view reaches), a residual above max_rmse_ratio × clean_rmse is a
        failure: a cloud slid or rolled onto a wrong part of the target fits it worse.
    min_axis_margin: if set, poses shifted along the source's first principal axis (the
        arm's: a cropped tube can slide along it) are refined too; the best wins, and if
        the best of those ending more than axis_tolerance away along the axis scores
        within min_axis_margin of it (score = fitness − rmse / final ICP distance), the
        answer is ambiguous: a failure.
    """

    voxel: float = 0.005
    feature_radius: float = 0.025
    feature_scales: tuple[float, ...] = (0.5, 1.0, 1.5)
    normal_radius: float = 0.010
    persistence_alpha: float = 1.0
    min_persistent: int = 40
    edge_consistency: float = 0.9
    ransac_iterations: int = 20000
    ransac_hypotheses: int = 3
    icp_distances: tuple[float, ...] = (0.010, 0.005, 0.003)
    icp_iterations: int = 60
    icp_relative: float = 1e-7
    max_tilt_deg: float | None = None
    upright_search: bool = True
    upright_step: float = 0.0125
    upright_candidates: int = 4
    min_fitness: float = 0.5
    max_rmse: float = 0.003
    clean_rmse: float | None = None
    max_rmse_ratio: float = 2.5
    min_axis_margin: float | None = None
    axis_tolerance: float = 0.01
    seed: int = 0  # of the feature RANSAC's samples: registration is a pure function of its input

    def __post_init__(self) -> None:
        for name in ("voxel", "feature_radius", "normal_radius", "max_rmse"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 m, got {getattr(self, name)!r}")
        if not self.icp_distances or min(self.icp_distances) <= 0:
            raise ValueError(f"icp_distances must be positive metres, got {self.icp_distances!r}")
        if not (0 <= self.min_fitness <= 1):
            raise ValueError(f"min_fitness must be in [0, 1], got {self.min_fitness!r}")
        if self.ransac_hypotheses < 0 or self.ransac_iterations < 1 or self.icp_iterations < 1:
            raise ValueError("ransac_hypotheses must be >= 0, ransac_iterations and icp_iterations >= 1")
        if self.clean_rmse is not None and not self.clean_rmse > 0:
            raise ValueError(f"clean_rmse must be > 0 m or None, got {self.clean_rmse!r}")
        if not self.max_rmse_ratio >= 1:
            raise ValueError(f"max_rmse_ratio must be >= 1, got {self.max_rmse_ratio!r}")
        if self.min_axis_margin is not None and not self.min_axis_margin >= 0:
            raise ValueError(f"min_axis_margin must be >= 0 or None, got {self.min_axis_margin!r}")
        if not self.axis_tolerance > 0:
            raise ValueError(f"axis_tolerance must be > 0 m, got {self.axis_tolerance!r}")
        if self.ransac_hypotheses == 0 and not (self.upright_search and self.max_tilt_deg is not None):
            raise ValueError("with ransac_hypotheses=0 the upright search (max_tilt_deg set) must propose hypotheses")


class RegistrationResult(NamedTuple):
    """T_target_source maps source points onto the target (4×4)."""

    T_target_source: np.ndarray
    rmse: float  # m, point-to-plane residual over the final ICP inliers
    fitness: float  # fraction of source points with a target point within the final ICP distance
    success: bool
    rmse_history: np.ndarray  # m, residual after every ICP iteration (all stages, in order)
    reason: str  # why it failed ("" on success)
    # What failed, for a caller to act on (None on success): "input" (too few points),
    # "no-hypothesis", "tilt", "overlap", "residual", "ambiguous-axis".
    failure: str | None = None
    # Score of the best pose minus that of the best pose ending elsewhere along the
    # source's principal axis (inf when none was found or the check is off).
    axis_margin: float = float("inf")


def failure(reason: str, kind: str = "input") -> RegistrationResult:
    return RegistrationResult(np.eye(4), float("inf"), 0.0, False, np.zeros(0), reason, kind)


def as_points(points: np.ndarray, name: str) -> np.ndarray:
    """Validate an (N, 3) finite array in metres."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points in metres, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return arr


def to_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(points, dtype=np.float64)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.array(normals, dtype=np.float64))
    return cloud


def estimate_normals(cloud: o3d.geometry.PointCloud, radius: float, viewpoint: np.ndarray | None) -> None:
    """Normals from neighbours, oriented towards `viewpoint` (the sensor) or up (+z)."""
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    if viewpoint is None:
        pts = np.asarray(cloud.points)
        viewpoint = pts.mean(axis=0) + [0.0, 0.0, 1.0] if len(pts) else np.zeros(3)
    cloud.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))


def persistent_features(cloud: o3d.geometry.PointCloud, config: RegistrationConfig) -> tuple[np.ndarray, np.ndarray]:
    """(indices, features) of points whose FPFH is distinctive at every scale.

    Features at each radius; the mean feature over all scales and points; per scale the
    RMS of L1 distances to it; unique = distance > alpha × RMS; persistent = unique at all
    scales. The descriptor kept for matching is the base-scale one. If fewer than
    `min_persistent` points pass, alpha is relaxed (a small cloud still gets keypoints).
    """
    feats = []
    for s in config.feature_scales:
        f = o3d.pipelines.registration.compute_fpfh_feature(
            cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=s * config.feature_radius, max_nn=100))
        feats.append(np.asarray(f.data).T)  # (N, 33)
    mean = np.mean([f.mean(axis=0) for f in feats], axis=0)
    dists = [np.abs(f - mean).sum(axis=1) for f in feats]
    base = feats[int(np.argmin(np.abs(np.asarray(config.feature_scales) - 1.0)))]
    alpha = config.persistence_alpha
    while True:
        unique = np.ones(len(base), dtype=bool)
        for d in dists:
            unique &= d > alpha * np.sqrt(np.mean(d**2))
        if unique.sum() >= min(config.min_persistent, len(base)) or alpha <= 0.05:
            break
        alpha *= 0.8
    idx = np.flatnonzero(unique)
    return idx, base[idx]


def _feature(values: np.ndarray) -> o3d.pipelines.registration.Feature:
    f = o3d.pipelines.registration.Feature()
    f.data = np.ascontiguousarray(values.T, dtype=np.float64)
    return f


def _tilt_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0))))


@contextmanager
def one_thread() -> Iterator[None]:
    """Open3D on one thread: its ICP sums the normal equations over threads in an order
    that varies from call to call (T differs by ~1e-15 between repeats on 2 threads,
    measured); on one thread it is bit-identical."""
    n = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(n)


def icp(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    init: np.ndarray,
    config: RegistrationConfig,
    record: bool = False,
) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Point-to-plane ICP over the stages of `config.icp_distances`.

    Returns (T, rmse, fitness, history). With `record`, ICP runs one iteration per call
    so that the residual after every iteration is kept (the paper's convergence figure);
    otherwise each stage is one Open3D call and history holds the stage ends.
    """
    T = np.asarray(init, dtype=np.float64).copy()
    history: list[float] = []
    method = _reg.TransformationEstimationPointToPlane()
    src_pts = np.asarray(source.points)
    tgt_pts, tgt_nrm = np.asarray(target.points), np.asarray(target.normals)
    rmse, fitness = float("inf"), 0.0
    tree = cKDTree(tgt_pts)
    for dist in config.icp_distances:
        if record:
            prev = np.inf
            for _ in range(config.icp_iterations):
                with one_thread():
                    r = _reg.registration_icp(source, target, dist, T, method, _reg.ICPConvergenceCriteria(max_iteration=1))
                T = np.asarray(r.transformation)
                rmse, fitness = _plane_residual(src_pts, tgt_pts, tgt_nrm, T, dist, tree)
                history.append(rmse)
                if prev - rmse <= config.icp_relative * max(prev, 1e-12) and np.isfinite(prev):
                    break
                prev = rmse
        else:
            with one_thread():
                r = _reg.registration_icp(
                    source, target, dist, T, method,
                    _reg.ICPConvergenceCriteria(config.icp_relative, config.icp_relative, config.icp_iterations))
            T = np.asarray(r.transformation)
    if not record:
        rmse, fitness = _plane_residual(src_pts, tgt_pts, tgt_nrm, T, config.icp_distances[-1], tree)
        history.append(rmse)
    return T, rmse, fitness, np.asarray(history)


def _plane_residual(src_pts, tgt_pts, tgt_nrm, T, dist, tree: cKDTree) -> tuple[float, float]:
    """RMS point-to-plane distance of source points with a target neighbour within `dist`,
    and the fraction of such points (fitness)."""
    moved = src_pts @ T[:3, :3].T + T[:3, 3]
    d, idx = tree.query(moved, distance_upper_bound=dist)
    hit = np.isfinite(d)
    if not hit.any():
        return float("inf"), 0.0
    res = np.einsum("ij,ij->i", moved[hit] - tgt_pts[idx[hit]], tgt_nrm[idx[hit]])
    return float(np.sqrt(np.mean(res**2))), float(hit.mean())


class Prepared(NamedTuple):
    """A cloud ready for registration: full resolution with normals, and its keypoints."""

    full: o3d.geometry.PointCloud  # for ICP (normals set)
    coarse: o3d.geometry.PointCloud  # voxel-downsampled, with normals
    key_points: o3d.geometry.PointCloud  # persistent points of `coarse`
    key_features: o3d.pipelines.registration.Feature


def prepare(
    points: np.ndarray,
    config: RegistrationConfig,
    normals: np.ndarray | None = None,
    viewpoint: np.ndarray | None = None,
    features: bool = True,
    normals_needed: bool = False,
) -> Prepared:
    """Normals (estimated unless given), voxel downsampling and persistent features.

    Without `features` a source cloud needs no normals (point-to-plane ICP uses the
    target's), so none are estimated unless given or `normals_needed` (a target)."""
    full = to_cloud(points, normals)
    if normals is None and (features or normals_needed):
        estimate_normals(full, config.normal_radius, viewpoint)
    coarse = full.voxel_down_sample(config.voxel)
    if not features:
        return Prepared(full, coarse, coarse, _feature(np.zeros((0, 33))))
    # Voxel averaging shortens normals; FPFH wants unit ones.
    coarse.normalize_normals()
    idx, feats = persistent_features(coarse, config)
    return Prepared(full, coarse, coarse.select_by_index(idx), _feature(feats))


def global_hypotheses(source: Prepared, target: Prepared, config: RegistrationConfig) -> list[np.ndarray]:
    """Seeded RANSAC over persistent-feature matches (`ransac.match_features`, ours:
    Open3D's feature-matching RANSAC is not repeatable) → up to `ransac_hypotheses`
    distinct candidates T_target_source, largest overlap first."""
    src = np.asarray(source.key_points.points)
    tgt = np.asarray(target.key_points.points)
    found = match_features(src, tgt, np.asarray(source.key_features.data).T, np.asarray(target.key_features.data).T,
                           1.5 * config.voxel, config.edge_consistency, config.ransac_iterations,
                           config.ransac_hypotheses, config.seed, config.max_tilt_deg)
    return [T for T in found.transforms]


def _footprint(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit first principal axis of the horizontal footprint (z ignored)."""
    c = points.mean(axis=0)
    xy = points[:, :2] - c[:2]
    w, v = np.linalg.eigh(xy.T @ xy)
    return c, np.r_[v[:, np.argmax(w)], 0.0]


def upright_hypotheses(source: np.ndarray, target: np.ndarray, tree: cKDTree, step: float, dist: float,
                       n_best: int = 3, max_points: int = 200) -> list[np.ndarray]:
    """Hypotheses for two clouds that both stand upright (+z up): rotation about z that
    aligns their footprint axes (both 180° flips), shifts along the target's axis by
    `step` that keep the source on the target (a partial view's centroid is not the
    whole arm's), and the source's top at the height of the target's top over the
    stretch it covers (the arm tapers). Each is scored by the fraction of (subsampled) source points within
    `dist` of the target; the `n_best // 2` best of each flip are returned."""
    cs, a_s = _footprint(source)
    ct, a_t = _footprint(target)
    sub = source[:: max(1, len(source) // max_points)]
    s_t = target @ a_t
    half = 0.5 * np.ptp(s_t)
    shifts = np.arange(-half, half + 1e-12, step)
    out = []
    for flip in (0.0, np.pi):
        scored = []
        theta = np.arctan2(a_t[1], a_t[0]) - np.arctan2(a_s[1], a_s[0]) + flip
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        t = ct - R @ cs
        rotated = sub @ R.T + t
        # Tops at one height, compared over the same stretch of arm (it tapers: a partial
        # view's top is not the whole arm's).
        span = rotated @ a_t
        z_src = np.percentile(source[:, 2], 98)
        # Only shifts that keep the source on the target (within 2 cm at either end).
        fits = (span.min() + shifts >= s_t.min() - 0.02) & (span.max() + shifts <= s_t.max() + 0.02)
        if not fits.any():
            fits = np.abs(shifts) == np.abs(shifts).min()
        offsets = np.empty((int(fits.sum()), 3))
        for i, shift in enumerate(shifts[fits]):
            inside = (s_t >= span.min() + shift) & (s_t <= span.max() + shift)
            z_tgt = np.percentile(target[inside, 2], 98) if inside.any() else np.percentile(target[:, 2], 98)
            offsets[i] = shift * a_t + [0.0, 0.0, z_tgt - z_src - t[2]]
        moved = rotated[None, :, :] + offsets[:, None, :]
        d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=dist)
        hits = np.isfinite(d).reshape(len(offsets), -1).mean(axis=1)
        for offset, hit in zip(offsets, hits):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t + offset
            scored.append((float(hit), T))
        # The best of each flip: a partial arm can fit its flipped self better than a
        # slightly shifted true pose at this coarse stage; ICP decides between them.
        scored.sort(key=lambda x: -x[0])
        out += [T for _, T in scored[: max(1, n_best // 2)]]
    return out


_TREES: dict[tuple[int, str], tuple[Prepared, cKDTree]] = {}


def _cached_tree(prepared: Prepared, which: str) -> cKDTree:
    """k-d tree of a prepared target's `which` ("coarse"/"full") points, kept while the
    same target is reused (the template across re-registrations)."""
    key = (id(prepared), which)
    hit = _TREES.get(key)
    if hit is None or hit[0] is not prepared:
        for k in [k for k, v in _TREES.items() if v[0] is not prepared]:
            del _TREES[k]
        hit = (prepared, cKDTree(np.asarray(getattr(prepared, which).points)))
        _TREES[key] = hit
    return hit[1]


def _coarse_tree(prepared: Prepared) -> cKDTree:
    return _cached_tree(prepared, "coarse")


def _full_tree(prepared: Prepared) -> cKDTree:
    return _cached_tree(prepared, "full")


def align_prepared(
    source: Prepared,
    target: Prepared,
    config: RegistrationConfig,
    init: np.ndarray | None = None,
    record: bool = False,
) -> RegistrationResult:
    """Global hypotheses (unless `init` is given) refined by ICP; the lowest error wins."""
    if init is not None:
        candidates = [np.asarray(init, dtype=np.float64)]
    else:
        candidates = []
        if config.max_tilt_deg is not None and config.upright_search:
            tgt = np.asarray(target.coarse.points)
            candidates += upright_hypotheses(np.asarray(source.coarse.points), tgt, _coarse_tree(target),
                                             config.upright_step, 1.5 * config.voxel, config.upright_candidates)
        if config.ransac_hypotheses > 0:
            candidates += global_hypotheses(source, target, config)
        if not candidates:
            return failure("global registration found no consistent feature matches", "no-hypothesis")
    best, fine, margin, shift, top = candidates[0], config, float("inf"), 0.0, None
    if len(candidates) > 1 or (init is None and config.min_axis_margin is not None):
        # Refine hypotheses on the coarse clouds (cheap), then only the best at full
        # resolution: score = fitness − rmse / d (both 0…1), so a flip that fits part of the arm loses.
        coarse_cfg = _coarse_config(config)
        d = coarse_cfg.icp_distances[-1]
        scored = [x for x in (_refine_coarse(T0, source, target, config, coarse_cfg) for T0 in candidates) if x]
        if not scored:
            return failure(f"every hypothesis tilts the vertical by more than {config.max_tilt_deg}° after ICP", "tilt")
        top = max(scored, key=lambda x: x[0])
        if config.min_axis_margin is not None:
            scored += [x for x in (_refine_coarse(T0, source, target, config, coarse_cfg)
                                   for T0 in _axis_shifts(top[1], source, target, config)) if x]
            top = max(scored, key=lambda x: x[0])
            margin, shift = _axis_margin(top, scored, np.asarray(source.coarse.points), config.axis_tolerance)
        best = top[2] if record else top[1]
        if record:
            # From the raw hypothesis, coarse stages first: the record shows ICP's whole convergence.
            stages = sorted(set(coarse_cfg.icp_distances) | set(config.icp_distances), reverse=True)
            fine = replace(config, icp_distances=tuple(stages))
        else:
            # The coarse stages already ran on the coarse clouds; finish with the finer ones.
            fine = replace(config, icp_distances=tuple(x for x in config.icp_distances if x < d) or config.icp_distances[-1:])
    T, rmse, fitness, history = icp(source.full, target.full, best, fine, record=record)
    if record and top is not None and _apart(T, top[1], np.asarray(source.coarse.points)):
        # At full resolution ICP from the raw hypothesis can slide elsewhere than on the
        # coarse clouds (where the hypothesis was judged): also run it from the judged
        # pose, and keep the better of the two.
        alt = icp(source.full, target.full, top[1], fine, record=True)
        if _final_score(*alt[:3], config) > _final_score(T, rmse, fitness, config):
            T, rmse, fitness, history = alt
    kind, reason = _judge(T, rmse, fitness, margin, shift, config)
    return RegistrationResult(T, rmse, fitness, kind is None, history, reason, kind, margin)


def _refine_coarse(T0: np.ndarray, source: Prepared, target: Prepared, config: RegistrationConfig,
                   coarse_cfg: RegistrationConfig) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(score, T after coarse ICP, T0), or None if ICP slid it off the table (tilt prior).

    Judged at the final inlier distance against the full target: at the coarse distance
    a flipped partial arm scores as well as the true pose."""
    T, _, _, _ = icp(source.coarse, target.coarse, T0, coarse_cfg)
    if config.max_tilt_deg is not None and _tilt_deg(T) > config.max_tilt_deg:
        return None
    d_fine = config.icp_distances[-1]
    rmse, fit = _plane_residual(np.asarray(source.coarse.points), np.asarray(target.full.points),
                                np.asarray(target.full.normals), T, d_fine, _full_tree(target))
    return fit - (rmse / d_fine if np.isfinite(rmse) else 1.0), T, T0


def _apart(Ta: np.ndarray, Tb: np.ndarray, src: np.ndarray, shift: float = 0.005, angle_deg: float = 2.0) -> bool:
    """Two poses of `src` more than `shift` apart at its centroid or `angle_deg` in rotation."""
    c = src.mean(axis=0)
    cos = np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2, -1.0, 1.0)
    moved = np.linalg.norm((Ta[:3, :3] - Tb[:3, :3]) @ c + Ta[:3, 3] - Tb[:3, 3])
    return bool(moved > shift or np.degrees(np.arccos(cos)) > angle_deg)


def _final_score(T: np.ndarray, rmse: float, fitness: float, config: RegistrationConfig) -> float:
    """fitness − rmse / final ICP distance; −inf for a pose the tilt prior rejects."""
    if config.max_tilt_deg is not None and _tilt_deg(T) > config.max_tilt_deg:
        return -np.inf
    return fitness - (rmse / config.icp_distances[-1] if np.isfinite(rmse) else 1.0)


def _principal_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = points.mean(axis=0)
    q = points - c
    return c, np.linalg.eigh(q.T @ q)[1][:, -1]


def _axis_shifts(T: np.ndarray, source: Prepared, target: Prepared, config: RegistrationConfig,
                 n_best: int = 3, max_points: int = 200, min_overlap: float = 0.8) -> list[np.ndarray]:
    """T moved along the source's principal axis (in the target frame) by every
    `upright_step` over the target's extent; the `n_best` local maxima of the overlap
    profile (fraction of subsampled source points within 1.5 voxels of the target)
    away from T itself that keep at least `min_overlap` × T's own overlap (a shift off
    the target's end cannot compete; refining it would only cost time)."""
    src = np.asarray(source.coarse.points)
    sub = src[:: max(1, len(src) // max_points)]
    moved = sub @ T[:3, :3].T + T[:3, 3]
    c, a = _principal_axis(moved)
    s_t = (np.asarray(target.coarse.points) - c) @ a
    step = config.upright_step
    shifts = np.arange(np.floor(s_t.min() / step) * step, s_t.max() + step, step)
    dist, _ = _coarse_tree(target).query((moved[None] + shifts[:, None, None] * a).reshape(-1, 3),
                                         distance_upper_bound=1.5 * config.voxel)
    hits = np.isfinite(dist).reshape(len(shifts), -1).mean(axis=1)
    own = float(np.isfinite(_coarse_tree(target).query(moved, distance_upper_bound=1.5 * config.voxel)[0]).mean())
    pad = np.r_[-1.0, hits, -1.0]
    peak = (pad[1:-1] >= pad[:-2]) & (pad[1:-1] >= pad[2:]) & (np.abs(shifts) > config.axis_tolerance)
    peak &= (hits > 0) & (hits >= min_overlap * own)
    order = np.flatnonzero(peak)[np.argsort(-hits[peak], kind="stable")][:n_best]
    out = []
    for k in order:
        Ts = T.copy()
        Ts[:3, 3] += shifts[k] * a
        out.append(Ts)
    return out


def _axis_margin(top, scored, src: np.ndarray, tolerance: float) -> tuple[float, float]:
    """(score margin, shift m) of the best-scoring pose that ends more than `tolerance`
    from `top` along the source's principal axis; (inf, 0) if there is none."""
    moved = src @ top[1][:3, :3].T + top[1][:3, 3]
    c, a = _principal_axis(moved)
    best_other, shift = -np.inf, 0.0
    for score, T, _ in scored:
        s = float((src.mean(axis=0) @ T[:3, :3].T + T[:3, 3] - c) @ a)
        if abs(s) > tolerance and score > best_other:
            best_other, shift = score, s
    return (float(top[0] - best_other), shift) if np.isfinite(best_other) else (float("inf"), 0.0)


def _judge(T, rmse, fitness, margin, shift, config: RegistrationConfig) -> tuple[str | None, str]:
    """(failure kind or None, reason) of a registration result against the checks of `config`."""
    if config.max_tilt_deg is not None and _tilt_deg(T) > config.max_tilt_deg:
        return "tilt", f"result tilts the vertical by {_tilt_deg(T):.1f}° > {config.max_tilt_deg}°"
    if fitness < config.min_fitness:
        return "overlap", f"overlap {fitness:.2f} < {config.min_fitness}"
    if not rmse <= config.max_rmse:
        return "residual", f"rmse {rmse * 1e3:.2f} mm > {config.max_rmse * 1e3:.2f} mm"
    if config.clean_rmse is not None and rmse > config.max_rmse_ratio * config.clean_rmse:
        return "residual", (f"residual {rmse / config.clean_rmse:.1f}x the clean level ({rmse * 1e3:.2f} mm vs "
                            f"{config.clean_rmse * 1e3:.2f} mm; at most {config.max_rmse_ratio}x)")
    if config.min_axis_margin is not None and margin < config.min_axis_margin:
        return "ambiguous-axis", (f"ambiguous along the arm's axis: a pose {shift * 1e3:+.0f} mm along it scores within "
                                  f"{max(margin, 0.0):.3f} of the best (margin needed {config.min_axis_margin})")
    return None, ""


def _coarse_config(config: RegistrationConfig) -> RegistrationConfig:
    d = max(config.icp_distances[-1], 1.5 * config.voxel)
    return replace(config, icp_distances=(max(config.icp_distances[0], 2 * d), d), icp_iterations=30)


def register_clouds(
    source: np.ndarray,
    target: np.ndarray,
    *,
    global_init: bool = True,
    init: np.ndarray | None = None,
    viewpoint: np.ndarray | None = None,
    config: RegistrationConfig = RegistrationConfig(),
    record: bool = False,
) -> RegistrationResult:
    """Rigid T_target_source aligning `source` onto `target` ((N, 3) arrays, metres).

    global_init: persistent-FPFH RANSAC first (several seeded hypotheses, best ICP error
    wins); False: ICP only, from `init` (identity by default). viewpoint: the sensor
    position both clouds were seen from, to orient normals (default: above each cloud).
    record: keep the ICP residual after every iteration in `rmse_history`.
    Too few points give a failure result (success False, `reason` says why);
    malformed arrays raise ValueError.
    """
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.shape != (4, 4) or not np.all(np.isfinite(init)):
            raise ValueError(f"init must be a finite 4x4 transform, got shape {init.shape}")
    for name, arr in (("source", src), ("target", tgt)):
        if len(arr) < MIN_POINTS:
            return failure(f"{name} has {len(arr)} points; registration needs at least {MIN_POINTS}")
    ps = prepare(src, config, viewpoint=viewpoint, features=global_init)
    pt = prepare(tgt, config, viewpoint=viewpoint, features=global_init, normals_needed=True)
    for name, p in (("source", ps), ("target", pt)):
        if global_init and len(p.coarse.points) < MIN_POINTS:
            return failure(f"{name} spans only {len(p.coarse.points)} voxels of {config.voxel * 1e3:.1f} mm; "
                           f"global registration needs at least {MIN_POINTS}")
    if not global_init and init is None:
        init = np.eye(4)
    return align_prepared(ps, pt, config, init=None if global_init else init, record=record)
