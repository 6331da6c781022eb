"""Occlusion experiment (Sec. IV): crop P_c by planes across its first principal axis."""

from __future__ import annotations

import numpy as np

from russ_sim.registration.align import as_points

# The paper's four crops as kept ranges of the first principal axis (fractions of its extent):
# planes at 10 %, 20 %, 40 % (the part before the plane removed) and two planes at 10 % and 90 %.
PAPER_CROPS: dict[str, tuple[float, float]] = {
    "10%": (0.10, 1.0),
    "20%": (0.20, 1.0),
    "40%": (0.40, 1.0),
    "10%+90%": (0.10, 0.90),
}


def crop_principal(points: np.ndarray, keep: tuple[float, float]) -> np.ndarray:
    """Points whose position along the first principal axis, as a fraction of the cloud's
    extent from its minimum, lies in `keep` = (lo, hi), 0 ≤ lo < hi ≤ 1."""
    pts = as_points(points, "points")
    lo, hi = keep
    if not (0.0 <= lo < hi <= 1.0):
        raise ValueError(f"keep must be (lo, hi) with 0 <= lo < hi <= 1, got {keep!r}")
    if len(pts) < 3:
        raise ValueError(f"need at least 3 points to find a principal axis, got {len(pts)}")
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    s = centred @ axis
    f = (s - s.min()) / max(s.max() - s.min(), 1e-12)
    return pts[(f >= lo) & (f <= hi)]
