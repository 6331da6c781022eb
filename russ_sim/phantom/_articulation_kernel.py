"""Compiled point maps of the elbow (articulation.py holds the model and its NumPy form).

The sensors map points every frame: the camera's skin mesh (19 k vertices) to its
articulated pose, the B-mode's pixels and the collision heightfields' cells back to the
rest arm. An articulation is packed as one float64 vector (`pack`):
[J_x, J_y, J_z, x_e, h, θ, ψ] (θ, ψ in radians).

No fastmath: the maps' rounding must not depend on whether numba's disk cache was warm.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

MAX_STEPS = 64  # a safeguarded Newton step: ~5 reach 1e-15 in the weight; the bisection fallback 2⁻⁶⁴


@njit(cache=True, inline="always")
def _weight(x, xe, h):
    t = (x - xe + h) / (2.0 * h)
    if t <= 0.0:
        return 0.0
    if t >= 1.0:
        return 1.0
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True, inline="always")
def _turn_cs(dx, dy, dz, ca, sa, cb, sb):
    """R_y(−a)·R_x(b)·d, from the angles' cosines and sines."""
    y1 = cb * dy - sb * dz
    z1 = sb * dy + cb * dz
    return ca * dx - sa * z1, y1, sa * dx + ca * z1


@njit(cache=True, inline="always")
def _turn(dx, dy, dz, a, b):
    return _turn_cs(dx, dy, dz, np.cos(a), np.sin(a), np.cos(b), np.sin(b))


@njit(cache=True, inline="always")
def _unturn_cs(dx, dy, dz, ca, sa, cb, sb):
    """(R_y(−a)·R_x(b))ᵀ·d = R_x(−b)·R_y(a)·d, from the angles' cosines and sines."""
    x1 = ca * dx + sa * dz
    z1 = -sa * dx + ca * dz
    return x1, cb * dy + sb * z1, -sb * dy + cb * z1


@njit(cache=True, inline="always")
def _unturn(dx, dy, dz, a, b):
    return _unturn_cs(dx, dy, dz, np.cos(a), np.sin(a), np.cos(b), np.sin(b))


@njit(cache=True, inline="always")
def rest_point(qx, qy, qz, art):
    """The rest point of the articulated point q: the weight w solving
    w = smoothstep(x(w)), x(w) the rest station of R(w)ᵀ(q − J) (exact shortcuts where
    w is 0 or 1)."""
    jx, jy, jz, xe, h, th, ps = art[0], art[1], art[2], art[3], art[4], art[5], art[6]
    dx, dy, dz = qx - jx, qy - jy, qz - jz
    if _weight(qx, xe, h) == 0.0:  # g(0) = 0: the upper arm, where the map is the identity
        return qx, qy, qz
    ca, sa = art[7], art[8]
    if _weight(jx + ca * dx + sa * dz, xe, h) == 1.0:  # g(1) = 0: the rigid forearm
        rx, ry, rz = _unturn_cs(dx, dy, dz, ca, sa, art[9], art[10])
        return jx + rx, jy + ry, jz + rz
    # Newton's method on g(w) = smoothstep(x(w)) − w, kept inside the bracket [lo, hi]
    # of the sign change (a step out of it bisects instead)
    lo, hi = 0.0, 1.0
    w = 0.5
    for _ in range(MAX_STEPS):
        a = w * th
        c, s = np.cos(a), np.sin(a)
        t = (jx + c * dx + s * dz - xe + h) / (2.0 * h)
        if t <= 0.0:
            g, slope = -w, 0.0
        elif t >= 1.0:
            g, slope = 1.0 - w, 0.0
        else:
            g, slope = t * t * (3.0 - 2.0 * t) - w, 6.0 * t * (1.0 - t) / (2.0 * h)
        if g == 0.0:
            break
        if g > 0.0:
            lo = w
        else:
            hi = w
        dg = slope * th * (c * dz - s * dx) - 1.0
        step = w - g / dg if dg != 0.0 else -1.0
        if not (lo < step < hi):
            step = 0.5 * (lo + hi)
        if abs(step - w) <= 1e-15:
            w = step
            break
        w = step
    rx, ry, rz = _unturn(dx, dy, dz, w * th, w * ps)
    return jx + rx, jy + ry, jz + rz


@njit(cache=True, inline="always")
def articulated_point(px, py, pz, art):
    """q = J + R(w(p_x))·(p − J)."""
    jx, jy, jz, xe, h, th, ps = art[0], art[1], art[2], art[3], art[4], art[5], art[6]
    w = _weight(px, xe, h)
    if w == 0.0:
        return px, py, pz
    if w == 1.0:  # the rigid forearm
        qx, qy, qz = _turn_cs(px - jx, py - jy, pz - jz, art[7], art[8], art[9], art[10])
        return jx + qx, jy + qy, jz + qz
    qx, qy, qz = _turn(px - jx, py - jy, pz - jz, w * th, w * ps)
    return jx + qx, jy + qy, jz + qz


@njit(cache=True, parallel=True)
def rest_points(q, art, out):
    """out[i] = the rest point of q[i] (N, 3)."""
    for i in prange(q.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = rest_point(q[i, 0], q[i, 1], q[i, 2], art)


@njit(cache=True, parallel=True)
def articulated_points(p, art, out):
    """out[i] = the articulated position of the rest point p[i] (N, 3)."""
    for i in prange(p.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = articulated_point(p[i, 0], p[i, 1], p[i, 2], art)


@njit(cache=True, parallel=True)
def articulated_normals(p, n, art, out):
    """out[i] = R(w(p[i]))·n[i]: a rest normal turned with its point (the blend's stretch,
    under 1.5·θ·(height above J)/2h, is left out: shading only)."""
    for i in prange(p.shape[0]):
        w = _weight(p[i, 0], art[3], art[4])
        out[i, 0], out[i, 1], out[i, 2] = _turn(n[i, 0], n[i, 1], n[i, 2], w * art[5], w * art[6])


@njit(cache=True)
def _trig(th, ps):
    """cos θ, sin θ, cos ψ, sin ψ by the kernels' own maths (NumPy's may round differently)."""
    return np.cos(th), np.sin(th), np.cos(ps), np.sin(ps)


def pack(centre: np.ndarray, station: float, half_width: float, flexion_rad: float, rotation_rad: float) -> np.ndarray:
    return np.array([*np.asarray(centre, float), station, half_width, flexion_rad, rotation_rad,
                     *_trig(float(flexion_rad), float(rotation_rad))], dtype=np.float64)


@njit(cache=True, inline="always")
def _bilinear(grid, x0, y0, dx, dy, x, y):
    """grid (rows: y, columns: x) at (x, y), bilinear; 0 off the grid."""
    nr, nc = grid.shape
    fx, fy = (x - x0) / dx, (y - y0) / dy
    if not (0.0 <= fx <= nc - 1 and 0.0 <= fy <= nr - 1):
        return 0.0
    i, j = min(int(fx), nc - 2), min(int(fy), nr - 2)
    tx, ty = fx - i, fy - j
    return ((1 - tx) * (1 - ty) * grid[j, i] + tx * (1 - ty) * grid[j, i + 1]
            + (1 - tx) * ty * grid[j + 1, i] + tx * ty * grid[j + 1, i + 1])


@njit(cache=True, parallel=True)
def bent_heights(xy, R, t, art, top, x0, y0, dx, dy, iterations, out):
    """Heights of the bent skin above cells xy (N, 2) of a part's heightfield: the point
    z above a cell, in {ph} R·(x, y, z) + t, whose rest point lies on the rest skin (top:
    its height grid, rows y, columns x from (x0, y0) by (dx, dy)), by the fixed point
    z ← z + top(rest_xy) − rest_z from the rest height; 0 where the line misses the skin.
    A cell's height is the bent skin's whichever part that skin belongs to: over the
    crease both parts' fields hold the same surface, with no gap between them."""
    for n in prange(xy.shape[0]):
        x, y = xy[n, 0], xy[n, 1]
        z = _bilinear(top, x0, y0, dx, dy, x, y)
        for _ in range(iterations):
            if z <= 0.0:
                break
            qx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
            qy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
            qz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
            rx, ry, rz = rest_point(qx, qy, qz, art)
            h = _bilinear(top, x0, y0, dx, dy, rx, ry)
            if h <= 0.0:
                z = 0.0
                break
            z += h - rz
            if abs(h - rz) < 1e-9:  # converged (a nanometre)
                break
        out[n] = max(z, 0.0)
