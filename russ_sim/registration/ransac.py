"""Seeded RANSAC for planes and feature matches, vectorised in NumPy.

Hand-written because Open3D's RANSAC (`segment_plane`,
`registration_ransac_based_on_feature_matching`) is not repeatable: it draws in parallel
threads, and one input gives different answers even with `o3d.utility.random.seed` and
one thread. Here every draw comes from a numpy Generator of an explicit seed, all minimal
samples are drawn at once, hypotheses are scored by their inliers and the best one is
refined by least squares on its inliers. Sums are element-wise (no BLAS, no threads), so
one input gives one bit-identical answer on every machine and thread count.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

# The plane fits (marker, chessboard, support plane) are pure functions of their input:
# one fixed seed makes them repeatable without a caller's seed.
PLANE_SEED = 0
_CHUNK = 1 << 22  # points × hypotheses scored at once (memory bound, ~32 MB of float64)
_SCORE_POINTS = 4000


def _dot3(points: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(N, K) = points (N, 3) · vectors (K, 3)ᵀ with a fixed summation order (no BLAS)."""
    return points[:, 0, None] * vectors[:, 0] + points[:, 1, None] * vectors[:, 1] + points[:, 2, None] * vectors[:, 2]


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T (4, 4) applied to points (N, 3), element-wise (no BLAS)."""
    return _dot3(points, T[:3, :3]) + T[:3, 3]


def _plane_lsq(points: np.ndarray) -> np.ndarray:
    """Least-squares plane (n, d) through `points`: n is the covariance's smallest eigenvector."""
    c = points.mean(axis=0)
    q = points - c
    cov = np.array([[np.sum(q[:, i] * q[:, j]) for j in range(3)] for i in range(3)])
    n = np.linalg.eigh(cov)[1][:, 0]
    return np.r_[n, -float(n @ c)]


def fit_plane(points: np.ndarray, threshold: float, iterations: int, seed: int = PLANE_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Plane a x + b y + c z + d = 0 (unit normal, sign as found) with the most points
    within `threshold` (m) among `iterations` seeded 3-point samples, refined by least
    squares on its inliers; returns (plane (4,), inlier mask)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"a plane fit needs an (N >= 3, 3) array of points, got shape {pts.shape}")
    if not threshold > 0 or iterations < 1:
        raise ValueError(f"threshold must be > 0 m and iterations >= 1, got {threshold!r} and {iterations!r}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(pts), size=(iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    normal = np.cross(b - a, c - a)
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-12  # collinear or repeated samples span no plane
    if not ok.any():
        raise ValueError("the points span no plane (all samples collinear)")
    normal = normal[ok] / norm[ok, None]
    d = -np.sum(normal * a[ok], axis=1)
    # Hypotheses are ranked on an even subsample (a count of thousands ranks them as well
    # as one of all points); the inliers and the refinement use every point.
    score = pts[:: max(1, len(pts) // _SCORE_POINTS)]
    counts = np.zeros(len(normal), dtype=np.int64)
    step = max(1, _CHUNK // len(score))
    for k in range(0, len(normal), step):
        counts[k:k + step] = np.count_nonzero(np.abs(_dot3(score, normal[k:k + step]) + d[k:k + step]) < threshold, axis=0)
    best = int(np.argmax(counts))  # the first of equal counts: a fixed choice
    inliers = np.abs(_dot3(pts, normal[best:best + 1])[:, 0] + d[best]) < threshold
    plane = _plane_lsq(pts[inliers])
    # One more pass with the refined plane's inliers (the sample's plane is noisier).
    refined = np.abs(_dot3(pts, plane[None, :3])[:, 0] + plane[3]) < threshold
    if refined.sum() >= 3:
        inliers = refined
        plane = _plane_lsq(pts[inliers])
    return plane, inliers


def kabsch(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """Batched least-squares rigid transforms: src, tgt (K, n, 3) → (K, 4, 4) mapping src onto tgt."""
    cs, ct = src.mean(axis=1), tgt.mean(axis=1)
    a, b = src - cs[:, None], tgt - ct[:, None]
    H = np.einsum("kni,knj->kij", a, b)
    U, _, Vt = np.linalg.svd(H)
    det = np.sign(np.linalg.det(np.einsum("kji,klj->kil", Vt, U)))  # det(V Uᵀ)
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(det == 0, 1.0, det)
    R = np.einsum("kji,kjl,kml->kim", Vt, D, U)  # V D Uᵀ
    T = np.zeros((len(src), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = ct - np.einsum("kij,kj->ki", R, cs)
    T[:, 3, 3] = 1.0
    return T


class FeatureMatch(NamedTuple):
    transforms: np.ndarray  # (H, 4, 4) distinct hypotheses, best first
    inliers: np.ndarray  # (H,) source key points within the distance of a target key point
    correspondences: int  # number of feature correspondences (one per source key point)


def _inlier_counts(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, dist: float) -> np.ndarray:
    """(K,) correspondences (src_i, tgt_i) with ‖T src_i − tgt_i‖ < dist, for each of K transforms."""
    out = np.zeros(len(T), dtype=np.int64)
    step = max(1, _CHUNK // max(len(src), 1))
    d2 = dist * dist
    for k in range(0, len(T), step):
        R, t = T[k:k + step, :3, :3], T[k:k + step, :3, 3]
        e2 = np.zeros((len(src), len(R)))
        for i in range(3):
            e = _dot3(src, R[:, i]) + t[:, i] - tgt[:, i, None]
            e2 += e * e
        out[k:k + step] = np.count_nonzero(e2 < d2, axis=0)
    return out


def _overlap_counts(src: np.ndarray, tree: cKDTree, T: np.ndarray, dist: float) -> np.ndarray:
    """(K,) source points with a target point (k-d tree) within dist, for each of K transforms."""
    out = np.zeros(len(T), dtype=np.int64)
    step = max(1, (1 << 18) // max(len(src), 1))
    for k in range(0, len(T), step):
        Tk = T[k:k + step]
        moved = np.einsum("kij,nj->kni", Tk[:, :3, :3], src) + Tk[:, None, :3, 3]
        d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=dist)
        out[k:k + step] = np.count_nonzero(np.isfinite(d).reshape(len(Tk), -1), axis=1)
    return out


def _refine(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, dist: float, rounds: int = 2) -> tuple[np.ndarray, int]:
    """Least squares on the inlier correspondences of T, repeated `rounds` times."""
    n = int(_inlier_counts(src, tgt, T[None], dist)[0])
    for _ in range(rounds):
        moved = _apply(T, src)
        inl = np.sum((moved - tgt) ** 2, axis=1) < dist * dist
        if inl.sum() < 3:
            break
        T_new = kabsch(src[inl][None], tgt[inl][None])[0]
        n_new = int(_inlier_counts(src, tgt, T_new[None], dist)[0])
        if n_new < n:
            break
        T, n = T_new, n_new
    return T, n


def _distinct(Ta: np.ndarray, Tb: np.ndarray, angle_deg: float, shift: float) -> bool:
    cos = np.clip((np.trace(Ta[:3, :3].T @ Tb[:3, :3]) - 1) / 2, -1.0, 1.0)
    return bool(np.degrees(np.arccos(cos)) > angle_deg or np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) > shift)


def match_features(
    src_points: np.ndarray,
    tgt_points: np.ndarray,
    src_features: np.ndarray,
    tgt_features: np.ndarray,
    dist: float,
    edge_ratio: float,
    iterations: int,
    n_best: int,
    seed: int,
    max_tilt_deg: float | None = None,
    distinct_deg: float = 10.0,
    distinct_m: float = 0.01,
) -> FeatureMatch:
    """RANSAC over feature correspondences: each source key point is matched to the target
    key point of nearest descriptor (k-d tree, exact); `iterations` seeded triples of
    matches; a triple whose edge lengths differ by more than `edge_ratio` between the
    clouds, or whose own points land farther than `dist` apart, is rejected (the checks
    of Open3D's edge-length and distance checkers); the rest are scored by the matches
    within `dist` (optionally only those tilting +z by at most `max_tilt_deg`). The best
    `n_best` mutually distinct hypotheses (more than `distinct_deg` or `distinct_m` apart)
    are refined by least squares on their inliers."""
    src_points = np.asarray(src_points, dtype=np.float64)
    tgt_points = np.asarray(tgt_points, dtype=np.float64)
    empty = FeatureMatch(np.zeros((0, 4, 4)), np.zeros(0, dtype=np.int64), 0)
    if len(src_points) < 3 or len(tgt_points) < 3 or n_best < 1:
        return empty
    _, j = cKDTree(np.asarray(tgt_features, dtype=np.float64)).query(np.asarray(src_features, dtype=np.float64))
    s_all, t_all = src_points, tgt_points[j]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(s_all), size=(iterations, 3))
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])]
    s, t = s_all[idx], t_all[idx]  # (K, 3, 3)
    keep = np.ones(len(idx), dtype=bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        ls = np.linalg.norm(s[:, a] - s[:, b], axis=1)
        lt = np.linalg.norm(t[:, a] - t[:, b], axis=1)
        keep &= (ls > edge_ratio * lt) & (lt > edge_ratio * ls)
    s, t = s[keep], t[keep]
    if not len(s):
        return empty
    T = kabsch(s, t)
    moved = np.einsum("kij,knj->kni", T[:, :3, :3], s) + T[:, None, :3, 3]
    keep = np.all(np.sum((moved - t) ** 2, axis=2) < dist * dist, axis=1)
    if max_tilt_deg is not None:
        keep &= T[:, 2, 2] >= np.cos(np.radians(max_tilt_deg))
    T = T[keep]
    if not len(T):
        return empty
    # Scored like Open3D's fitness: source key points with any target key point within
    # `dist` (geometric overlap). Counting agreeing matches instead favours flips of a
    # near-symmetric arm, whose few distinctive features match wrongly.
    counts = _overlap_counts(src_points, cKDTree(tgt_points), T, dist)
    order = np.argsort(-counts, kind="stable")
    chosen: list[np.ndarray] = []
    scores: list[int] = []
    for k in order:
        if counts[k] < 3 or len(chosen) >= n_best:
            break
        if all(_distinct(T[k], c, distinct_deg, distinct_m) for c in chosen):
            Tr = _refine(s_all, t_all, T[k], dist)[0]
            n = int(_overlap_counts(src_points, cKDTree(tgt_points), Tr[None], dist)[0])
            if n < counts[k] or (max_tilt_deg is not None and Tr[2, 2] < np.cos(np.radians(max_tilt_deg))):
                Tr, n = T[k], int(counts[k])
            chosen.append(Tr)
            scores.append(n)
    if not chosen:
        return empty
    return FeatureMatch(np.stack(chosen), np.asarray(scores, dtype=np.int64), len(s_all))
