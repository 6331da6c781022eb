"""Scan trajectory from the registered CT template (Sec. III-A, steps 4–6) and its update by T_mc.

1. Centerline: PCA of the artery surface cloud; bins of width d_in along the first
   principal axis, from the minimum to the maximum projection; each bin's mean point is a
   centre point.
2. Onto the skin: the centre point's z is replaced by z_max of the skin cloud and the
   mean of its K_st = 5 nearest skin points is the key point. **(ours)** z_max is taken
   over the skin points whose horizontal distance to the centre point is below
   `column_radius` (the skin right above it). The paper's global z_max drags key points
   towards the crest of a tapering arm: where the arm is 15 mm lower than its highest
   point, the nearest skin points to a point that high lie between the artery and the
   crest (~3 mm off for a 7 mm lateral artery offset). `z_rule="global"` keeps the paper's.
3. Smooth, evenly spaced key points (a smoothing spline through them, resampled by arc
   length), a surface normal at each from its skin neighbours — **(ours)** a local cubic
   height-field fit over ~3 point spacings, not the neighbours' mean facet normal, which
   misses by up to 4.5° on the curved skin — and a probe pose:
   z_p along the inward normal, x_p along the path (so the image plane Y–Z cuts the
   artery transversally), y_p = z_p × x_p.
All in the base frame {b}; the table is horizontal (+z_b up).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.interpolate import splev, splprep
from scipy.spatial import cKDTree

from russ_sim.registration.align import as_points

K_ST = 5  # nearest skin points averaged per key point (the paper's K_st)


class Trajectory(NamedTuple):
    """Probe poses along the artery, base frame."""

    positions: np.ndarray  # (N, 3) m, probe face centre on the skin
    rotations: np.ndarray  # (N, 3, 3) columns x_p, y_p, z_p in {b}
    normals: np.ndarray  # (N, 3) outward skin normal at each position
    arc_length: np.ndarray  # (N,) m from the first pose

    def quaternions(self) -> np.ndarray:
        """(N, 4) wxyz."""
        import mujoco

        out = np.empty((len(self.rotations), 4))
        for k, R in enumerate(self.rotations):
            mujoco.mju_mat2Quat(out[k], np.ascontiguousarray(R).ravel())
        return out


def centerline(artery_points: np.ndarray, bin_width: float = 0.01, min_points: int = 5) -> np.ndarray:
    """Centre points (M, 3): means of the artery cloud in bins of `bin_width` (m) along its
    first principal axis, ordered along that axis. Bins with fewer than `min_points` points
    are skipped."""
    pts = as_points(artery_points, "artery_points")
    if not bin_width > 0:
        raise ValueError(f"bin_width (d_in) must be > 0 m, got {bin_width!r}")
    if len(pts) < 3 * min_points:
        raise ValueError(f"artery cloud has {len(pts)} points; need at least {3 * min_points}")
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    s = (pts - mean) @ vt[0]
    edges = np.arange(s.min(), s.max() + bin_width, bin_width)
    which = np.clip(np.digitize(s, edges) - 1, 0, len(edges) - 2)
    centers = [pts[which == b].mean(axis=0) for b in range(len(edges) - 1) if np.sum(which == b) >= min_points]
    if len(centers) < 2:
        raise ValueError(f"artery cloud spans {s.max() - s.min():.3f} m: fewer than 2 bins of {bin_width} m")
    return np.asarray(centers)


def project_to_skin(centers: np.ndarray, skin_points: np.ndarray, k: int = K_ST, z_rule: str = "column",
                    column_radius: float = 0.004) -> np.ndarray:
    """Key points on the skin: z → z_max, then the mean of the k nearest skin points."""
    centers = as_points(centers, "centers")
    skin = as_points(skin_points, "skin_points")
    if z_rule not in ("column", "global"):
        raise ValueError(f"z_rule must be 'column' or 'global', got {z_rule!r}")
    if len(skin) < k:
        raise ValueError(f"skin cloud has {len(skin)} points; need at least k={k}")
    lifted = centers.copy()
    if z_rule == "global":
        lifted[:, 2] = skin[:, 2].max()
    else:
        flat = cKDTree(skin[:, :2])
        for i, c in enumerate(centers):
            near = flat.query_ball_point(c[:2], column_radius)
            lifted[i, 2] = skin[near, 2].max() if near else skin[:, 2].max()
    _, idx = cKDTree(skin).query(lifted, k=k)
    return skin[idx].mean(axis=1)


FIT_SPACINGS = 3.0  # surface-fit radius in units of the skin cloud's median point spacing
_MIN_FIT_POINTS = {3: 12, 2: 8, 1: 3}  # points a cubic / quadratic / plane fit needs (10, 6, 3 coefficients)


def _cubic_fit_normal(q: np.ndarray, nb: np.ndarray, n: np.ndarray, radius: float, iters: int = 2) -> np.ndarray:
    """Unit normal at q of a local height field w(u, v) (cubic, or quadratic / plane when few
    points) fitted by weighted least squares to the neighbours `nb`, in the tangent frame of
    the seed normal `n`; the frame is re-centred on the new normal `iters` times. Gaussian
    row scale exp(-rho² / (2 (radius/2)²)): the nearest points count most."""
    for _ in range(iters):
        a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        t1 = a - (a @ n) * n
        t1 /= np.linalg.norm(t1)
        t2 = np.array([n[1] * t1[2] - n[2] * t1[1], n[2] * t1[0] - n[0] * t1[2], n[0] * t1[1] - n[1] * t1[0]])
        d = (nb - q) / radius  # unit-free: a well-conditioned design matrix
        u, v, w = d @ t1, d @ t2, d @ n
        order = next((o for o in (3, 2, 1) if len(nb) >= _MIN_FIT_POINTS[o]), 0)
        if order == 0:
            break
        A = np.column_stack([u ** (o - j) * v ** j for o in range(order + 1) for j in range(o + 1)])
        sw = np.exp(-2.0 * (u * u + v * v))  # = exp(-rho² / (2 (radius/2)²)) in metres
        c = np.linalg.lstsq(A * sw[:, None], w * sw, rcond=None)[0]
        g = np.array([-c[1], -c[2], 1.0])  # columns 1, 2 are u, v: the gradient at q
        g /= np.linalg.norm(g)
        n = g[0] * t1 + g[1] * t2 + g[2] * n
    return n


def skin_normals(points: np.ndarray, skin_points: np.ndarray, skin_point_normals: np.ndarray | None = None,
                 k: int = 20, radius: float | None = None) -> np.ndarray:
    """Outward (+z-facing) unit normals at `points` of the surface the skin cloud samples.

    A seed normal from the k nearest skin points (the mean of their own normals when the
    cloud carries them, else their PCA plane) sets a tangent frame; a cubic height field
    fitted to the skin points within `radius` of the point gives the normal at the point
    itself (**ours**). `radius` defaults to FIT_SPACINGS × the median spacing of the skin
    points around `points` (~8 mm for the 12k-point template: 14–24 points; a quadratic
    over them is biased by degrees on the bumps, a cubic is not). The template's own
    normals are those of the mesh facets (2.5 mm rings): their neighbour mean misses the
    true normal by up to ~4.5° where bumps curve the skin (~6°/mm); the fit stays within
    ~1° on the twin's phantom."""
    skin = as_points(skin_points, "skin_points")
    pts = np.atleast_2d(np.asarray(points, float))
    tree = cKDTree(skin)
    _, idx = tree.query(pts, k=min(k, len(skin)))
    idx = idx.reshape(len(pts), -1)
    if skin_point_normals is not None:
        seed = np.asarray(skin_point_normals, float)[idx].mean(axis=1)
        seed /= np.linalg.norm(seed, axis=1, keepdims=True)
    else:
        seed = np.empty((len(pts), 3))
        for i, nb in enumerate(idx):
            seed[i] = np.linalg.svd(skin[nb] - skin[nb].mean(axis=0), full_matrices=False)[2][-1]
    if radius is None:
        near = np.unique(idx)
        spacing = np.median(tree.query(skin[near], k=2)[0][:, 1]) if len(skin) > 1 else 0.0
        radius = FIT_SPACINGS * spacing
    if not radius > 0:
        out = seed
    else:
        out = np.array([_cubic_fit_normal(q, skin[tree.query_ball_point(q, radius)], n, radius)
                        for q, n in zip(pts, seed)])
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(out[:, 2:3] < 0, -out, out)


def probe_rotations(tangents: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3, 3) probe frames: z_p = −normal, x_p = path tangent ⟂ z_p, y_p = z_p × x_p."""
    z = -np.asarray(normals, float)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = tangents - np.einsum("ij,ij->i", tangents, z)[:, None] * z
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("path tangent parallel to the skin normal: the path leaves the skin surface")
    x /= norm
    return np.stack([x, np.cross(z, x), z], axis=2)


def plan_trajectory(
    artery_points_base: np.ndarray,
    skin_points_base: np.ndarray,
    skin_normals_base: np.ndarray | None = None,
    bin_width: float = 0.01,
    spacing: float = 0.002,
    smoothing: float = 1e-6,
    z_rule: str = "column",
    normal_neighbours: int = K_ST,
) -> Trajectory:
    """The scan path over the artery: centerline → key points on the skin → smooth,
    evenly spaced (`spacing`, m) probe poses.

    Inputs are the registered template's artery and skin clouds in {b} (and the skin
    normals, if known, rotated into {b}). `bin_width` is d_in; `smoothing` the spline's
    (m² per key point). Each pose lies on the local tangent plane of the skin (its
    neighbours' mean point and normal), so poses stay smooth between skin samples."""
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 m, got {spacing!r}")
    skin = as_points(skin_points_base, "skin_points_base")
    key = project_to_skin(centerline(artery_points_base, bin_width), skin, z_rule=z_rule)
    if len(key) < 4:
        raise ValueError(f"only {len(key)} key points; a smooth path needs 4 (lower bin_width)")
    tck, _ = splprep(key.T, s=smoothing * len(key), k=3)
    u_dense = np.linspace(0, 1, 2000)
    dense = np.column_stack(splev(u_dense, tck))
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    s = np.arange(0.0, arc[-1] + 1e-9, spacing)
    u = np.interp(s, arc, u_dense)
    pos = np.column_stack(splev(u, tck))
    tangent = np.column_stack(splev(u, tck, der=1))
    _, idx = cKDTree(skin).query(pos, k=min(normal_neighbours, len(skin)))
    normals = skin_normals(pos, skin, skin_normals_base, k=normal_neighbours)
    # Onto the skin's local tangent plane (the spline chord sags under a convex surface).
    pos = pos - np.einsum("ij,ij->i", pos - skin[idx].mean(axis=1), normals)[:, None] * normals
    return Trajectory(pos, probe_rotations(tangent, normals), normals, s)


def map_trajectory(trajectory: Trajectory, T_mc: np.ndarray, start: int = 0) -> Trajectory:
    """The poses from index `start` on, moved by the phantom motion T_mc (4×4, {b})."""
    T_mc = np.asarray(T_mc, dtype=float)
    if T_mc.shape != (4, 4) or not np.all(np.isfinite(T_mc)):
        raise ValueError(f"T_mc must be a finite 4x4 transform, got shape {T_mc.shape}")
    if not 0 <= start < len(trajectory.positions):
        raise ValueError(f"start must index a pose in [0, {len(trajectory.positions)}), got {start}")
    R, t = T_mc[:3, :3], T_mc[:3, 3]
    sl = slice(start, None)
    return Trajectory(
        trajectory.positions[sl] @ R.T + t,
        np.einsum("ij,njk->nik", R, trajectory.rotations[sl]),
        trajectory.normals[sl] @ R.T,
        trajectory.arc_length[sl],
    )


def bend_trajectory(rest: Trajectory, arm) -> Trajectory:
    """The rest arm's path (CT frame) where a registration believes the arm is (`arm`: a
    russ_sim.registration.parts.ArmPose): each pose with its part, bent between the parts
    over the elbow; arc lengths stay (the path's own, on the rest arm)."""
    rot = arm.rotations(rest.positions, rest.rotations)
    turn = arm.rotations(rest.positions, np.tile(np.eye(3), (len(rest.positions), 1, 1)))
    return Trajectory(arm.points(rest.positions), rot, np.einsum("nij,nj->ni", turn, rest.normals), rest.arc_length)
