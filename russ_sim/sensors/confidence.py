"""Ultrasound confidence maps by random walks (Karamalis et al., MedIA 16(6), 2012).

Formulation of the authors' public reference code (confMap.m and its helpers):
  1. image normalised to [0, 1], then multiplied by the attenuation weight
     W = 1 − exp(−α·d), d the depth normalised to [0, 1];
  2. 8-neighbour lattice; edge value s = |A_i − A_j| normalised to [0, 1];
  3. γ added to every NON-vertical edge (horizontal and diagonal alike), then s
     normalised to [0, 1] again — as the MATLAB code does, and as MONAI's
     UltrasoundConfidenceMap (monai >= 1.4) does: its default map equals method="exact" to
     3e-8 on twin frames (scripts/compare_confidence.py);
  4. weights w = exp(−β s) + 1e-5, Laplacian L = D − W;
  5. Dirichlet seeds: the whole top row = 1 (the transducer), the whole bottom row = 0;
     the map is the random-walk probability x of the unseeded pixels, L_U x = −Bᵀ m.
Defaults α = 2, β = 90, γ = 0.05.

Two solvers of the SAME linear system:
  * "exact": SuperLU direct sparse solve at full resolution (the reference, ~1–3 s);
  * "fast": flexible conjugate gradients preconditioned by a semicoarsening multigrid
    K-cycle (column-strip smoother, Schaffer interpolation, Galerkin coarse operators;
    V(0,1) cycles, i.e. one forward strip sweep after each coarse correction and none
    before, with two inner CG steps on levels 1 and 2) followed by corrections of the
    pixel clusters that the hierarchy cannot see (see _confidence_mg), compiled with
    numba, stopped at a relative residual of `tol` (default 1e-5: 4–5 iterations on twin
    frames). The stopping rule was chosen on the error against "exact", not on the
    residual: speckle leaves small pixel islands tied to the rest by ε-weight edges, and
    the coarse levels under-resolve a smooth depth-band mode across the whole width,
    near-null modes that the residual understates. Measured on 84 550×375 twin B-mode
    frames (probe pressed at random points along and across the arm, 1–8 N, tilted up to
    ±0.25 rad, partly uncoupled; rendered as in tests/test_confidence.py), worst frame:
    tol 1e-5 mean 0.0042 / max 0.034 (4 iterations on 79 frames, 5 on 5); 8e-6 mean
    0.0041 / max 0.030 (5 on 21); 1.3e-5 max 0.051 (3 on 14 frames). A second set of 84,
    rendered in the same ranges with the current code: tol 1e-5 mean 0.0045 / max 0.048
    (4 iterations on 71, 5 on 11; one frame tilted 0.24 rad holds the max down to tol
    9e-6), 8e-6 max 0.033 (5 on 38), 1.3e-5 max 0.059.
    Solving a downsampled image instead is not a valid shortcut (mean error 0.17–0.24
    against the full-resolution map): the full-resolution system is solved.
"""

from __future__ import annotations

import threading
import warnings
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.sparse.linalg import spsolve

from . import _confidence_mg as mg

EPSILON = 1e-5  # added to every weight (reference code: 10e-6)
MAX_ITERATIONS = 200
TOL = 1e-5  # default stopping residual of "fast", chosen on the error vs "exact" (see above)
SYMMETRIC_BELOW = 1e-6  # tighter tolerances: V(1,1) cycles (better asymptotic rate, see _confidence_mg)
HIERARCHY_DTYPE = np.float32  # the preconditioner's arrays (half the bytes the cycles stream: 0.93x, measured)
OUTER_DTYPE = np.float32  # the outer CG's vectors at tol ≥ SYMMETRIC_BELOW (float64 below: see _confidence_mg)
METHODS = ("fast", "exact")


class EdgeWeights(NamedTuple):
    """Random-walk weights of the 8-neighbour lattice of an H×W image."""

    vertical: np.ndarray  # (H−1, W): (i, j)–(i+1, j)
    horizontal: np.ndarray  # (H, W−1): (i, j)–(i, j+1)
    diag_down_right: np.ndarray  # (H−1, W−1): (i, j)–(i+1, j+1)
    diag_down_left: np.ndarray  # (H−1, W−1): (i, j+1)–(i+1, j)


def edge_weights(image: np.ndarray, alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05) -> EdgeWeights:
    """Steps 1–4 of the reference formulation (see the module docstring)."""
    a = np.asarray(image, dtype=np.float64)
    lo, hi = a.min(), a.max()
    a = (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)
    depth = np.linspace(0.0, 1.0, a.shape[0])[:, None]
    a = a * (1.0 - np.exp(-alpha * depth))
    s_v = np.abs(a[1:, :] - a[:-1, :])
    s_h = np.abs(a[:, 1:] - a[:, :-1])
    s_d1 = np.abs(a[1:, 1:] - a[:-1, :-1])
    s_d2 = np.abs(a[1:, :-1] - a[:-1, 1:])
    s_max = max(s_v.max(), s_h.max(), s_d1.max(), s_d2.max())
    if s_max > 0:
        s_v, s_h, s_d1, s_d2 = s_v / s_max, s_h / s_max, s_d1 / s_max, s_d2 / s_max
    s_h, s_d1, s_d2 = s_h + gamma, s_d1 + gamma, s_d2 + gamma  # non-vertical edges only
    s_max = max(s_v.max(), s_h.max(), s_d1.max(), s_d2.max())
    if s_max > 0:
        s_v, s_h, s_d1, s_d2 = s_v / s_max, s_h / s_max, s_d1 / s_max, s_d2 / s_max
    return EdgeWeights(*(np.exp(-beta * s) + EPSILON for s in (s_v, s_h, s_d1, s_d2)))


def _check_image(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2 or a.shape[0] < 3 or a.shape[1] < 2:
        raise ValueError(f"image must be a 2-D array (rows = depth) of at least 3×2 pixels, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains NaN or infinite values")
    return a


def confidence_map(
    image: np.ndarray,
    alpha: float = 2.0,
    beta: float = 90.0,
    gamma: float = 0.05,
    method: str = "fast",
    tol: float = TOL,
    initial: np.ndarray | None = None,
) -> np.ndarray:
    """Confidence in [0, 1] per pixel, same shape as `image` (rows = depth).

    method: "fast" (multigrid-preconditioned CG, default) or "exact" (direct sparse solve).
    tol: relative residual at which "fast" stops. The default 1e-5 keeps the error
    against "exact" at mean ≤ 0.0045 / max ≤ 0.048 on two sets of 84 twin frames (the goal
    is < 0.01 / < 0.05); smaller values trade time for accuracy (8e-6: max 0.033, a fifth
    iteration on 45 % of the frames). initial: a previous map of the same
    shape to start "fast" from (consecutive frames of a sweep are similar). If "fast" has
    not converged after `MAX_ITERATIONS`, the exact solve is used and a RuntimeWarning
    says so.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    a = _check_image(image)
    H, W = a.shape
    if method == "exact":
        x = _solve_exact(edge_weights(a, alpha, beta, gamma), H, W)
    else:
        x0 = None
        if initial is not None:
            initial = np.asarray(initial, dtype=np.float64)
            if initial.shape != a.shape:
                raise ValueError(f"initial must have the image's shape {a.shape}, got {initial.shape}")
            x0 = np.ascontiguousarray(initial[1:-1])
        x, _ = _solve_fast_image(a, alpha, beta, gamma, tol, x0)
    out = np.empty((H, W), dtype=np.float32)
    _map_into(x.T, out)  # the fast path's x is the transpose of its (columns × rows) array
    return out


@njit(cache=True)
def _map_into(xt, out):
    """out (H × W) = the seeds and clip(xt.T, 0, 1), xt the (W × H−2) solution."""
    W, n = xt.shape
    for c in range(W):
        out[0, c] = 1.0
        out[n + 1, c] = 0.0
    for c in range(W):
        for r in range(n):
            out[r + 1, c] = min(max(xt[c, r], 0.0), 1.0)


def _degree(w: EdgeWeights, H: int, W: int) -> np.ndarray:
    deg = np.zeros((H, W))
    deg[1:, :] += w.vertical
    deg[:-1, :] += w.vertical
    deg[:, 1:] += w.horizontal
    deg[:, :-1] += w.horizontal
    deg[1:, 1:] += w.diag_down_right
    deg[:-1, :-1] += w.diag_down_right
    deg[1:, :-1] += w.diag_down_left
    deg[:-1, 1:] += w.diag_down_left
    return deg


def _rhs(w: EdgeWeights, H: int, W: int) -> np.ndarray:
    """Weights from the first unseeded row to the top seeds (value 1); bottom seeds are 0."""
    b = np.zeros((H - 2, W))
    b[0, :] += w.vertical[0, :]
    b[0, 1:] += w.diag_down_right[0, :]  # (0, j−1)–(1, j)
    b[0, :-1] += w.diag_down_left[0, :]  # (0, j+1)–(1, j)
    return b


def _solve_exact(w: EdgeWeights, H: int, W: int) -> np.ndarray:
    """Assemble L_U over the unseeded rows 1…H−2 and solve it directly (SuperLU)."""
    n_rows = H - 2
    idx = np.arange(n_rows * W).reshape(n_rows, W)
    rows, cols, vals = [], [], []

    def couple(a_idx: np.ndarray, b_idx: np.ndarray, weight: np.ndarray) -> None:
        rows.extend([a_idx.ravel(), b_idx.ravel()])
        cols.extend([b_idx.ravel(), a_idx.ravel()])
        vals.extend([-weight.ravel(), -weight.ravel()])

    couple(idx[:-1, :], idx[1:, :], w.vertical[1:-1, :])
    couple(idx[:, :-1], idx[:, 1:], w.horizontal[1:-1, :])
    couple(idx[:-1, :-1], idx[1:, 1:], w.diag_down_right[1:-1, :])
    couple(idx[:-1, 1:], idx[1:, :-1], w.diag_down_left[1:-1, :])
    deg = _degree(w, H, W)[1:-1]
    rows.append(idx.ravel())
    cols.append(idx.ravel())
    vals.append(deg.ravel())
    L = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(idx.size, idx.size))
    x = spsolve(L, _rhs(w, H, W).ravel(), permc_spec="MMD_AT_PLUS_A")
    return x.reshape(n_rows, W)


_workspaces = threading.local()  # per thread: {fine-grid shape: mg.Workspace}


def _workspace(W: int, n: int) -> mg.Workspace:
    cache = getattr(_workspaces, "by_shape", None)
    if cache is None:
        cache = _workspaces.by_shape = {}
    ws = cache.get((W, n))
    if ws is None:
        if len(cache) >= 4:  # a few image shapes at most in practice; bound the memory
            cache.clear()
        ws = cache[(W, n)] = mg.Workspace(W, n, HIERARCHY_DTYPE)
    return ws


def _solve_fast(w: EdgeWeights, H: int, W: int, tol: float, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
    """Multigrid-preconditioned CG on the same system (see _confidence_mg); returns the
    solution over the unseeded rows and the CG iteration count (−1: exact fallback)."""
    ws = _workspace(W, H - 2)
    mg.weights_stencil(w, *ws.fine(), ws.ground)
    x, iterations = _pcg(ws, tol, x0)
    if iterations < 0:
        return _solve_exact(w, H, W), -1
    return x.copy(), iterations  # the workspace's iterate is reused by the next solve


def _solve_fast_image(a: np.ndarray, alpha: float, beta: float, gamma: float, tol: float,
                      x0: np.ndarray | None) -> tuple[np.ndarray, int]:
    """As _solve_fast, with the edge weights computed in the same compiled pass that
    assembles the stencil (same numbers as edge_weights + fine_stencil, to rounding). The
    solution returned is the workspace's: valid until the next solve of this shape."""
    H, W = a.shape
    ws = _workspace(W, H - 2)
    C, S, E, SE, NE, b = ws.fine()
    mg.image_stencil(_compiled_image(a), alpha, beta, gamma, EPSILON,
                     C, S, E, SE, NE, b, ws.scratch, ws.ground)
    x, iterations = _pcg(ws, tol, x0)
    if iterations < 0:
        return _solve_exact(edge_weights(a, alpha, beta, gamma), H, W), -1
    return x, iterations


def _compiled_image(a: np.ndarray) -> np.ndarray:
    """The image as the compiled stencil reads it: uint8 (the B-mode), float32 or float64
    as they are (C order), anything else as float64."""
    if a.dtype in (np.uint8, np.float32, np.float64):
        return np.ascontiguousarray(a)
    return np.ascontiguousarray(a, dtype=np.float64)


def _pcg(ws: mg.Workspace, tol: float, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
    """Flexible CG on the workspace's fine stencil, preconditioned by one K-cycle and the
    cluster corrections per iteration (mg.Hierarchy.solve). Returns x (rows × columns: the
    transpose of the workspace's iterate, valid until the next solve of this shape) and
    the iteration count (−1: not converged)."""
    C, S, E, SE, NE, b = ws.fine()
    pre = tol < SYMMETRIC_BELOW
    hierarchy = mg.Hierarchy(C, S, E, SE, NE, workspace=ws, clusters=not pre)
    r, z, p, Ap, x = ws.outer(np.float64 if pre else OUTER_DTYPE)  # x: valid until the next solve here
    if x0 is not None:
        x[:] = x0.T
    iterations = hierarchy.solve(b, r, z, p, Ap, x, tol, warm=x0 is not None, max_iterations=MAX_ITERATIONS, pre=pre)
    if iterations < 0:
        warnings.warn(f"confidence_map: fast solver did not reach tol={tol} in {MAX_ITERATIONS} iterations; "
                      "used the exact solve", RuntimeWarning, stacklevel=4)
    return x.T, iterations


class CorrectionAngle(NamedTuple):
    theta: float  # rad; rotate the probe by R_p' = R_p · R_x(theta) (see correction_angle)
    barycenter: tuple[float, float]  # (row h, column w) in pixels, Eq. 4
    coupled_fraction: float  # share of pixels at or above T_com
    valid: bool  # False when no pixel reaches T_com (theta is then 0)


def correction_angle(confidence: np.ndarray, t_com: float = 0.5) -> CorrectionAngle:
    """In-plane correction angle from a confidence map (paper Eq. 4).

    The map is binarised at `t_com` (the paper gives no value; 0.5 is ours), its barycenter
    ζ_c = (1/ℵ_c) Σ C(h, w)·[h, w] taken over the binary image, and θ_c is the angle
    between the image's vertical and the line from the top-centre pixel to ζ_c.

    Sign convention (ours, against the probe's x axis): column w grows towards −y_p (Eq. 2:
    y_p = −(L_p/W_us)·w + L_p/2), so a barycenter right of centre means the well-coupled
    side is −y_p and θ_c > 0. Rotating the probe about its own x axis by +θ_c, i.e.
    R_p' = R_p · R_x(θ_c), turns the beam towards that side and presses the lifted +y_p
    edge of the face down into the skin. (Eq. 5 of the paper writes R_x(−η θ_c) in its own,
    unstated convention; with ours the update is R_x(+η θ_c).)
    """
    c = np.asarray(confidence, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"confidence must be a 2-D map, got shape {c.shape}")
    if not 0.0 < t_com < 1.0:
        raise ValueError(f"t_com must be in (0, 1), got {t_com}")
    binary = c >= t_com
    total = binary.sum()
    W = c.shape[1]
    if total == 0:
        return CorrectionAngle(0.0, (float("nan"), float("nan")), 0.0, False)
    rows, cols = np.nonzero(binary)
    h = rows.mean()
    w = cols.mean()
    top_centre = (W - 1) / 2.0
    theta = float(np.arctan2(w - top_centre, h))  # pixels are square (0.1 mm × 0.1 mm)
    return CorrectionAngle(theta, (float(h), float(w)), float(total / binary.size), True)
