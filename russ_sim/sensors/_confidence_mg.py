"""Semicoarsening multigrid for the confidence-map Laplacian (compiled with numba).

Why hand-written: the system changes every frame (the weights are the image), is strongly
anisotropic (γ makes every non-vertical edge ~100× weaker than a vertical one) and its
coefficients jump by 10⁵ at speckle and shadow edges. A general algebraic multigrid does
not cope (measured on a twin frame: pyamg 5.4 smoothed aggregation 0.67 s setup and no
convergence to 1e-6 in 100 CG iterations; Ruge–Stüben worse); the structured-grid scheme
below (Dendy's black-box idea, coarsened in x only) is O(N) in setup and cycle.

  * smoother: block Gauss–Seidel over two-column strips (0,1), (2,3), …, each strip's
    2-wide vertical chain solved exactly (block Thomas): the column solve handles any
    vertical anisotropy, and solving pairs of columns jointly relaxes the speckle islands
    that straddle two columns — the near-null modes that dominate the iteration count
    (measured on twin frames, CG iterations to 1e-6: single-column zebra lines 27, strips
    23 at the same cost per cycle);
  * coarsening: every second column, down to one column (solved exactly);
  * interpolation: operator-dependent, by solving each odd column's chain (Schaffer);
  * coarse operators: Galerkin, Pᵀ A P, which keeps a 9-point stencil on every level;
  * the V-cycle is symmetric (forward strips before, backward after), so it
    preconditions conjugate gradients;
  * the K-cycle used by the fast path (Hierarchy.k_cycle_into) replaces the coarse solve
    on level 2 by two flexible CG steps preconditioned by the cycle from level 2: the
    coarse levels lose accuracy at every semicoarsening (measured on twin frames, CG
    iterations to the error goal with an exact solve at level 1, 2, 3, 4: 7, 8, 10, 13;
    the V-cycle 14), which the inner steps largely recover. Its cycles are V(0,1): no
    pre-smoothing, one backward sweep after the correction. Measured on four twin frames
    at equal error vs the exact map: V(1,1) K-cycle 10 iterations at tol 1e-5 (mean
    ≤ 0.0009 / max ≤ 0.031), V(0,1) 9 at 5e-6 (≤ 0.0034 / 0.033) for 2/3 of the cost per
    cycle, same-run 116–126 vs 183–207 ms. K on levels 1 or 2+3 instead was no faster.
    Flexible CG outside, as this cycle is neither symmetric nor linear. Its asymptotic
    rate is worse (a 120×90 speckle image: 18 iterations to 1e-6, 114 to 1e-8), so below
    a tolerance of 1e-6 the fast path uses V(1,1) cycles (symmetric smoothing) instead.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.typed import List

K_LEVELS = (2,)  # levels whose problem is solved by two flexible CG steps (K-cycle)


@njit(cache=True)
def fine_stencil(wv, wh, wd1, wd2):
    """The Dirichlet-reduced Laplacian over unseeded image rows 1…H−2, plus its right-hand
    side (top row = 1, bottom row = 0). Weights as in confidence.EdgeWeights (image layout)."""
    H, W = wv.shape[0] + 1, wv.shape[1]
    n = H - 2
    C = np.zeros((W, n))
    S = np.zeros((W, n))
    E = np.zeros((W, n))
    SE = np.zeros((W, n))
    NE = np.zeros((W, n))
    b = np.zeros((W, n))
    for c in range(W):
        for r in range(n):
            i = r + 1  # image row
            d = wv[i - 1, c] + wv[i, c]
            if c > 0:
                d += wh[i, c - 1] + wd1[i - 1, c - 1] + wd2[i, c - 1]
            if c < W - 1:
                d += wh[i, c] + wd1[i, c] + wd2[i - 1, c]
            C[c, r] = d
            if r < n - 1:
                S[c, r] = wv[i, c]
            if c < W - 1:
                E[c, r] = wh[i, c]
                if r < n - 1:
                    SE[c, r] = wd1[i, c]
                if r > 0:
                    NE[c, r] = wd2[i - 1, c]
        b[c, 0] = wv[0, c]
        if c > 0:
            b[c, 0] += wd1[0, c - 1]
        if c < W - 1:
            b[c, 0] += wd2[0, c]
    return C, S, E, SE, NE, b


@njit(cache=True)
def _edge_exponents(image, alpha, beta, gamma, a, e):
    """Steps 1–3 of confidence.edge_weights: e[k, c, i] = −β·s for the edges of image node
    (i, c): k = 0 down, 1 right, 2 down-right, 3 (i, c+1)–(i+1, c). `a` is (W, H) scratch
    (the weighted image, transposed)."""
    H, W = image.shape
    lo = image[0, 0]
    hi = image[0, 0]
    for i in range(H):
        for c in range(W):
            v = image[i, c]
            lo = min(lo, v)
            hi = max(hi, v)
    scale = 1.0 / (hi - lo) if hi > lo else 0.0
    step = 1.0 / (H - 1)
    for i in range(H):
        att = 1.0 - np.exp(-alpha * (i * step))
        for c in range(W):
            a[c, i] = ((image[i, c] - lo) * scale) * att
    vmax = 0.0  # largest vertical difference
    dmax = 0.0  # largest non-vertical difference
    e[:] = 0.0
    for c in range(W):
        for i in range(H - 1):
            v = abs(a[c, i + 1] - a[c, i])
            e[0, c, i] = v
            vmax = max(vmax, v)
        if c + 1 < W:
            for i in range(H):
                v = abs(a[c + 1, i] - a[c, i])
                e[1, c, i] = v
                dmax = max(dmax, v)
            for i in range(H - 1):
                v1 = abs(a[c + 1, i + 1] - a[c, i])
                v2 = abs(a[c, i + 1] - a[c + 1, i])
                e[2, c, i] = v1
                e[3, c, i] = v2
                dmax = max(dmax, max(v1, v2))
    s1 = max(vmax, dmax)
    k1 = 1.0 / s1 if s1 > 0 else 1.0
    s2 = max(vmax * k1, dmax * k1 + gamma)
    k2 = 1.0 / s2 if s2 > 0 else 1.0
    for c in range(W):
        for i in range(H - 1):
            e[0, c, i] = -beta * ((e[0, c, i] * k1) * k2)
        if c + 1 < W:
            for i in range(H):
                e[1, c, i] = -beta * ((e[1, c, i] * k1 + gamma) * k2)
            for i in range(H - 1):
                e[2, c, i] = -beta * ((e[2, c, i] * k1 + gamma) * k2)
                e[3, c, i] = -beta * ((e[3, c, i] * k1 + gamma) * k2)


@njit(cache=True)
def _assemble(e, eps, C, S, E, SE, NE, b):
    """fine_stencil from the edge weights e[k, c, i] − eps (layout of _edge_exponents)."""
    W = e.shape[1]
    H = e.shape[2]
    n = H - 2
    C[:] = 0.0
    b[:] = 0.0
    for c in range(W):
        for i in range(H - 1):
            wv = e[0, c, i] + eps
            if i >= 1:
                C[c, i - 1] += wv
                if i + 1 <= n:
                    S[c, i - 1] = wv
            else:
                b[c, 0] += wv
            if i + 1 <= n:
                C[c, i] += wv
            if c + 1 < W:
                wd1 = e[2, c, i] + eps  # (i, c)–(i+1, c+1)
                wd2 = e[3, c, i] + eps  # (i, c+1)–(i+1, c)
                if i >= 1:
                    C[c, i - 1] += wd1
                    C[c + 1, i - 1] += wd2
                    if i + 1 <= n:
                        SE[c, i - 1] = wd1
                else:
                    b[c + 1, 0] += wd1
                    b[c, 0] += wd2
                if i + 1 <= n:
                    C[c + 1, i] += wd1
                    C[c, i] += wd2
                    NE[c, i] = wd2  # (c, r=i) – (c+1, r−1)
                if i >= 1:
                    wh = e[1, c, i] + eps
                    C[c, i - 1] += wh
                    C[c + 1, i - 1] += wh
                    E[c, i - 1] = wh
        S[c, n - 1] = 0.0
        SE[c, n - 1] = 0.0
        NE[c, 0] = 0.0
    for r in range(n):
        E[W - 1, r] = 0.0
        SE[W - 1, r] = 0.0
        NE[W - 1, r] = 0.0


def image_stencil(image, alpha, beta, gamma, eps, C, S, E, SE, NE, b, e):
    """Steps 1–4 of confidence.edge_weights fused with fine_stencil, written into the given
    (W, H−2) arrays; `e` is (5, W, H) scratch. Same numbers as
    fine_stencil(*confidence.edge_weights(image)) up to rounding. The exponentials are
    numpy's (vectorised: 6× numba's scalar exp, measured)."""
    _edge_exponents(image, alpha, beta, gamma, e[4], e[:4])
    np.exp(e[:4], out=e[:4])
    _assemble(e[:4], eps, C, S, E, SE, NE, b)


@njit(cache=True, error_model="numpy")  # no zero-division checks in the loop
def line_factor(C, S, c, cp, inv):
    """Thomas factors of column c's tridiagonal chain (diag C, off-diagonal −S) into cp, inv."""
    n = C.shape[1]
    inv[0] = 1.0 / C[c, 0]
    cp[0] = -S[c, 0] * inv[0]
    for r in range(1, n):
        inv[r] = 1.0 / (C[c, r] + S[c, r - 1] * cp[r - 1])
        cp[r] = -S[c, r] * inv[r]


@njit(cache=True, error_model="numpy")  # no zero-division checks in the loop
def strip_factor_into(C, S, E, SE, NE, f):
    """Block-Thomas factors of the two-column strips (c, c+1), c = 0, 2, 4, …, as
    f[c // 2, r, 0:7] (one contiguous record per block row).

    Unknowns per row u_r = (x[c, r], x[c+1, r]); D_r = [[C_c, −E], [−E, C_c+1]],
    L_r (to u_{r−1}) = [[−S_c, −NE_c], [−SE_c, −S_c+1]] (at r−1 / r), U_r = L_{r+1}ᵀ.
    Stores Dp_r⁻¹ (symmetric: a00, a01, a11) and G_r = Dp_r⁻¹ U_r (g00 … g11)."""
    m, n = C.shape
    for j in range(m // 2):
        c = 2 * j
        g00 = g01 = g10 = g11 = 0.0
        for r in range(n):
            d00 = C[c, r]
            d01 = -E[c, r]
            d11 = C[c + 1, r]
            if r > 0:
                l00 = -S[c, r - 1]
                l01 = -NE[c, r]
                l10 = -SE[c, r - 1]
                l11 = -S[c + 1, r - 1]
                d00 -= l00 * g00 + l01 * g10
                d01 -= l00 * g01 + l01 * g11
                d11 -= l10 * g01 + l11 * g11
            inv_det = 1.0 / (d00 * d11 - d01 * d01)
            a00 = d11 * inv_det
            a01 = -d01 * inv_det
            a11 = d00 * inv_det
            f[j, r, 0] = a00
            f[j, r, 1] = a01
            f[j, r, 2] = a11
            if r < n - 1:
                u00 = -S[c, r]
                u01 = -SE[c, r]
                u10 = -NE[c, r + 1]
                u11 = -S[c + 1, r]
                g00 = a00 * u00 + a01 * u10
                g01 = a00 * u01 + a01 * u11
                g10 = a01 * u00 + a11 * u10
                g11 = a01 * u01 + a11 * u11
            else:
                g00 = g01 = g10 = g11 = 0.0
            f[j, r, 3] = g00
            f[j, r, 4] = g01
            f[j, r, 5] = g10
            f[j, r, 6] = g11


def strip_factor(C, S, E, SE, NE):
    f = np.empty((max(C.shape[0] // 2, 1), C.shape[1], 7))
    strip_factor_into(C, S, E, SE, NE, f)
    return f


@njit(cache=True)
def _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1, fresh=False):
    """Exact joint solve of columns c and c+1 (c even) with columns c−1 and c+2 held
    (fresh: column c+2 is taken as 0 and not read)."""
    m, n = C.shape
    j = c // 2
    for r in range(n):
        s0 = b[c, r]
        if c > 0:
            s0 += E[c - 1, r] * x[c - 1, r]
            if r > 0:
                s0 += SE[c - 1, r - 1] * x[c - 1, r - 1]
            if r < n - 1:
                s0 += NE[c - 1, r + 1] * x[c - 1, r + 1]
        s1 = b[c + 1, r]
        if c + 2 < m and not fresh:
            s1 += E[c + 1, r] * x[c + 2, r]
            if r < n - 1:
                s1 += SE[c + 1, r] * x[c + 2, r + 1]
            if r > 0:
                s1 += NE[c + 1, r] * x[c + 2, r - 1]
        if r > 0:
            # s −= L_r y_{r−1}
            s0 += S[c, r - 1] * y0[r - 1] + NE[c, r] * y1[r - 1]
            s1 += SE[c, r - 1] * y0[r - 1] + S[c + 1, r - 1] * y1[r - 1]
        y0[r] = f[j, r, 0] * s0 + f[j, r, 1] * s1
        y1[r] = f[j, r, 1] * s0 + f[j, r, 2] * s1
    x[c, n - 1] = y0[n - 1]
    x[c + 1, n - 1] = y1[n - 1]
    for r in range(n - 2, -1, -1):
        x0 = y0[r] - f[j, r, 3] * x[c, r + 1] - f[j, r, 4] * x[c + 1, r + 1]
        x1 = y1[r] - f[j, r, 5] * x[c, r + 1] - f[j, r, 6] * x[c + 1, r + 1]
        x[c, r] = x0
        x[c + 1, r] = x1


@njit(cache=True)
def _relax_column(C, S, E, SE, NE, cp, inv, b, x, c, y):
    """Exact solve of column c alone with its neighbours held (cp, inv: its chain factors)."""
    m, n = C.shape
    for r in range(n):
        s = b[c, r]
        if c > 0:
            s += E[c - 1, r] * x[c - 1, r]
            if r > 0:
                s += SE[c - 1, r - 1] * x[c - 1, r - 1]
            if r < n - 1:
                s += NE[c - 1, r + 1] * x[c - 1, r + 1]
        if c < m - 1:
            s += E[c, r] * x[c + 1, r]
            if r < n - 1:
                s += SE[c, r] * x[c + 1, r + 1]
            if r > 0:
                s += NE[c, r] * x[c + 1, r - 1]
        y[r] = s
    y[0] = y[0] * inv[0]
    for r in range(1, n):
        y[r] = (y[r] + S[c, r - 1] * y[r - 1]) * inv[r]
    x[c, n - 1] = y[n - 1]
    for r in range(n - 2, -1, -1):
        x[c, r] = y[r] - cp[r] * x[c, r + 1]


@njit(cache=True)
def relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, reverse, y0, y1, fresh=False):
    """Block Gauss–Seidel over the strips (0, 1), (2, 3), …; with an odd column count the
    last column is solved alone (cp, inv: its chain factors). `reverse` runs the blocks
    backwards (the adjoint sweep, for a symmetric V-cycle). fresh (forward only): sweep
    from a zero guess without reading x first (x need not be initialised)."""
    m = C.shape[0]
    nb = (m + 1) // 2
    for k in range(nb):
        j = nb - 1 - k if reverse else k
        c = 2 * j
        if c + 1 < m:
            _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1, fresh)
        else:
            _relax_column(C, S, E, SE, NE, cp, inv, b, x, c, y0)


@njit(cache=True)
def relax_strips_corrected(C, S, E, SE, NE, cp, inv, f, b, x, xc, pw, pe, add, y0, y1):
    """The backward strip sweep after the coarse correction x (+)= P xc, without the
    prolongation pass: a block's exact solve never reads its own old values, and its right
    neighbour is already relaxed, so the only corrected values ever read are those of the
    left neighbour column (odd), formed just before the block needs them. add: x holds a
    pre-smoothed iterate (x += P xc); otherwise x was 0 (x = P xc) and need not be set."""
    m, n = C.shape
    mc = xc.shape[0]
    nb = (m + 1) // 2
    for k in range(nb):
        j = nb - 1 - k
        c = 2 * j
        if c > 0:
            o = c - 1  # odd: parents J = j − 1 and j
            for r in range(n):
                v = pw[o, r] * xc[j - 1, r]
                if j < mc:
                    v += pe[o, r] * xc[j, r]
                x[o, r] = x[o, r] + v if add else v
        if c + 1 < m:
            _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1)
        else:
            _relax_column(C, S, E, SE, NE, cp, inv, b, x, c, y0)


@njit(cache=True)
def _apply(C, S, E, SE, NE, x, out, want_dot):
    """out = A x for the 9-point stencil; returns x·out if want_dot (same pass)."""
    m, n = C.shape
    dot = 0.0
    for c in range(m):
        for r in range(n):
            s = C[c, r] * x[c, r]
            if r > 0:
                s -= S[c, r - 1] * x[c, r - 1]
            if r < n - 1:
                s -= S[c, r] * x[c, r + 1]
            if c > 0:
                s -= E[c - 1, r] * x[c - 1, r]
                if r > 0:
                    s -= SE[c - 1, r - 1] * x[c - 1, r - 1]
                if r < n - 1:
                    s -= NE[c - 1, r + 1] * x[c - 1, r + 1]
            if c < m - 1:
                s -= E[c, r] * x[c + 1, r]
                if r < n - 1:
                    s -= SE[c, r] * x[c + 1, r + 1]
                if r > 0:
                    s -= NE[c, r] * x[c + 1, r - 1]
            out[c, r] = s
            if want_dot:
                dot += x[c, r] * s
    return dot


@njit(cache=True)
def apply_operator(C, S, E, SE, NE, x, out):
    """out = A x for the 9-point stencil."""
    _apply(C, S, E, SE, NE, x, out, False)


@njit(cache=True)
def apply_operator_dot(C, S, E, SE, NE, x, out):
    """out = A x and returns x·out (one pass, for conjugate gradients)."""
    return _apply(C, S, E, SE, NE, x, out, True)


@njit(cache=True)
def residual(C, S, E, SE, NE, b, x, out):
    """out = b − A x."""
    apply_operator(C, S, E, SE, NE, x, out)
    m, n = C.shape
    for c in range(m):
        for r in range(n):
            out[c, r] = b[c, r] - out[c, r]


@njit(cache=True, error_model="numpy")  # no zero-division checks in the loop
def interpolation_weights_into(C, S, E, SE, NE, pw, pe):
    """Odd column i takes pw·(column i−1) + pe·(column i+1), row by row; even columns are
    coarse points (pw = 1, pe = 0), so (pw, pe) are also the two parent weights of a node.

    The weights follow Schaffer's semicoarsening (SIAM J. Sci. Comput. 20(1), 1998): solve
    the odd column's own vertical chain with its west (east) couplings as the source, so a
    node tied strongly to its column takes the weights of the whole chain segment, not the
    ratio of its own tiny horizontal links (a pointwise ratio made coarse basis functions
    rough along the column and stalled the V-cycle at a factor 0.95 on speckle). The chain
    is solved without its seed links (Neumann ends) so that pw + pe = 1 and a smooth error
    is interpolated exactly next to the seeded rows too.
    """
    m, n = C.shape
    cp = np.empty(n)
    for i in range(0, m, 2):
        for r in range(n):
            pw[i, r] = 1.0
            pe[i, r] = 0.0
    for i in range(1, m, 2):
        for r in range(n):
            west = E[i - 1, r]
            if r > 0:
                west += SE[i - 1, r - 1]
            if r < n - 1:
                west += NE[i - 1, r + 1]
            east = 0.0
            if i < m - 1:
                east = E[i, r] + SE[i, r] + NE[i, r]
            pw[i, r] = west
            pe[i, r] = east
        # Thomas on tridiag(−S, west + east + vertical links, −S), two right-hand sides
        for r in range(n):
            d = pw[i, r] + pe[i, r] + S[i, r]
            if r > 0:
                d += S[i, r - 1] + S[i, r - 1] * cp[r - 1]
                inv = 1.0 / d
                pw[i, r] = (pw[i, r] + S[i, r - 1] * pw[i, r - 1]) * inv
                pe[i, r] = (pe[i, r] + S[i, r - 1] * pe[i, r - 1]) * inv
            else:
                inv = 1.0 / d
                pw[i, r] *= inv
                pe[i, r] *= inv
            cp[r] = -S[i, r] * inv
        for r in range(n - 2, -1, -1):
            pw[i, r] -= cp[r] * pw[i, r + 1]
            pe[i, r] -= cp[r] * pe[i, r + 1]


def interpolation_weights(C, S, E, SE, NE):
    pw, pe = np.empty(C.shape), np.empty(C.shape)
    interpolation_weights_into(C, S, E, SE, NE, pw, pe)
    return pw, pe


@njit(cache=True)
def _entry(C, S, E, SE, NE, c, r, dc, dr):
    """A[(c, r), (c+dc, r+dr)] of the symmetric 9-point stencil (0 outside the grid)."""
    m, n = C.shape
    c2, r2 = c + dc, r + dr
    if c2 < 0 or c2 >= m or r2 < 0 or r2 >= n:
        return 0.0
    if dc == 0:
        if dr == 0:
            return C[c, r]
        return -S[c, r] if dr == 1 else -S[c, r - 1]
    if dc == 1:
        if dr == 0:
            return -E[c, r]
        return -SE[c, r] if dr == 1 else -NE[c, r]
    if dr == 0:
        return -E[c - 1, r]
    return -NE[c - 1, r + 1] if dr == 1 else -SE[c - 1, r - 1]


@njit(cache=True)
def _ap_column(C, S, E, SE, NE, W1, W2, c, out):
    """Row c of A·P: fine column c against coarse columns c//2 − 1 … c//2 + 2, as
    out[dr + 1, G − c//2 + 1, r] (a small buffer, reused: the full A·P does not fit cache).
    Node g's parents are column g//2 with weight W1 and g//2 + 1 with weight W2."""
    m, n = C.shape
    out[:] = 0.0
    base = c // 2
    k = 1
    for r in range(n):
        a = C[c, r]
        out[1, k, r] += a * W1[c, r]
        out[1, k + 1, r] += a * W2[c, r]
    for r in range(n - 1):
        a = -S[c, r]
        out[2, k, r] += a * W1[c, r + 1]
        out[2, k + 1, r] += a * W2[c, r + 1]
    for r in range(1, n):
        a = -S[c, r - 1]
        out[0, k, r] += a * W1[c, r - 1]
        out[0, k + 1, r] += a * W2[c, r - 1]
    if c + 1 < m:
        k = (c + 1) // 2 - base + 1
        for r in range(n):
            a = -E[c, r]
            out[1, k, r] += a * W1[c + 1, r]
            out[1, k + 1, r] += a * W2[c + 1, r]
        for r in range(n - 1):
            a = -SE[c, r]
            out[2, k, r] += a * W1[c + 1, r + 1]
            out[2, k + 1, r] += a * W2[c + 1, r + 1]
        for r in range(1, n):
            a = -NE[c, r]
            out[0, k, r] += a * W1[c + 1, r - 1]
            out[0, k + 1, r] += a * W2[c + 1, r - 1]
    if c > 0:
        k = (c - 1) // 2 - base + 1
        for r in range(n):
            a = -E[c - 1, r]
            out[1, k, r] += a * W1[c - 1, r]
            out[1, k + 1, r] += a * W2[c - 1, r]
        for r in range(n - 1):
            a = -NE[c - 1, r + 1]
            out[2, k, r] += a * W1[c - 1, r + 1]
            out[2, k + 1, r] += a * W2[c - 1, r + 1]
        for r in range(1, n):
            a = -SE[c - 1, r - 1]
            out[0, k, r] += a * W1[c - 1, r - 1]
            out[0, k + 1, r] += a * W2[c - 1, r - 1]


@njit(cache=True)
def galerkin_into(C, S, E, SE, NE, pw, pe, Cc, Sc, Ec, SEc, NEc):
    """Pᵀ A P on the coarse grid of columns 0, 2, 4, … (a 9-point stencil again).

    Per coarse column J: the rows of AP of fine columns 2J−1, 2J, 2J+1 (each fine node
    against coarse columns c//2 − 1 … c//2 + 2), then Pᵀ(AP) for the five stored
    directions only (pw, pe as from interpolation_weights: the parent weights)."""
    m, n = C.shape
    mc = (m + 1) // 2
    prev = np.zeros((3, 4, n))  # AP row of column 2J − 1
    cur = np.zeros((3, 4, n))
    nxt = np.zeros((3, 4, n))
    for J in range(mc):
        c = 2 * J
        _ap_column(C, S, E, SE, NE, pw, pe, c, cur)
        if c + 1 < m:
            _ap_column(C, S, E, SE, NE, pw, pe, c + 1, nxt)
        for r in range(n):
            # f = 2J (weight 1, base J), 2J−1 (pe, base J−1), 2J+1 (pw, base J)
            cc = cur[1, 1, r]
            ss = cur[2, 1, r]
            ee = cur[1, 2, r]
            se = cur[2, 2, r]
            ne = cur[0, 2, r]
            if c - 1 >= 0:
                w = pe[c - 1, r]
                cc += w * prev[1, 2, r]
                ss += w * prev[2, 2, r]
            if c + 1 < m:
                w = pw[c + 1, r]
                cc += w * nxt[1, 1, r]
                ss += w * nxt[2, 1, r]
                ee += w * nxt[1, 2, r]
                se += w * nxt[2, 2, r]
                ne += w * nxt[0, 2, r]
            Cc[J, r] = cc
            Sc[J, r] = -ss
            Ec[J, r] = -ee
            SEc[J, r] = -se
            NEc[J, r] = -ne
        prev, nxt = nxt, prev


def galerkin(C, S, E, SE, NE, pw, pe):
    shape = ((C.shape[0] + 1) // 2, C.shape[1])
    out = tuple(np.empty(shape) for _ in range(5))
    galerkin_into(C, S, E, SE, NE, pw, pe, *out)
    return out


@njit(cache=True)
def _restrict(res, pw, pe, out):
    m, n = res.shape
    mc = out.shape[0]
    for J in range(mc):
        c = 2 * J
        for r in range(n):
            s = res[c, r]
            if c - 1 >= 0:
                s += pe[c - 1, r] * res[c - 1, r]
            if c + 1 < m:
                s += pw[c + 1, r] * res[c + 1, r]
            out[J, r] = s


@njit(cache=True)
def _restrict_after_sweep(E, SE, NE, x, pw, pe, bc):
    """Restricted residual after one forward strip sweep from a zero guess, without the
    9-point residual: each strip was solved exactly with its right neighbour still at 0,
    so the residual is 0 on every strip's first column and, on its second column c, is
    just the coupling to the later update of column c + 1 (residual + _restrict in exact
    arithmetic, at a sixth of the work)."""
    m, n = x.shape
    mc = bc.shape[0]
    bc[:] = 0.0
    for c in range(1, m - 1, 2):
        J = c // 2
        for r in range(n):
            v = E[c, r] * x[c + 1, r]
            if r < n - 1:
                v += SE[c, r] * x[c + 1, r + 1]
            if r > 0:
                v += NE[c, r] * x[c + 1, r - 1]
            bc[J, r] += pw[c, r] * v
            if J + 1 < mc:
                bc[J + 1, r] += pe[c, r] * v


@njit(cache=True)
def _prolong_add(ec, pw, pe, x):
    m, n = x.shape
    mc = ec.shape[0]
    for c in range(m):
        if c % 2 == 0:
            for r in range(n):
                x[c, r] += ec[c // 2, r]
        else:
            J = (c - 1) // 2
            for r in range(n):
                v = pw[c, r] * ec[J, r]
                if J + 1 < mc:
                    v += pe[c, r] * ec[J + 1, r]
                x[c, r] += v


@njit(cache=True)
def _setup(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes):
    """Every level below the finest: interpolation, Galerkin operator, smoother factors."""
    L = len(Cs)
    for k in range(L):
        C, S, E, SE, NE = Cs[k], Ss[k], Es[k], SEs[k], NEs[k]
        m = C.shape[0]
        if m % 2 == 1:  # a lone last column (and the coarsest level): chain factors
            line_factor(C, S, m - 1, cps[k], invs[k])
        if k == L - 1:
            break
        strip_factor_into(C, S, E, SE, NE, fs[k])
        interpolation_weights_into(C, S, E, SE, NE, pws[k], pes[k])
        galerkin_into(C, S, E, SE, NE, pws[k], pes[k], Cs[k + 1], Ss[k + 1], Es[k + 1], SEs[k + 1], NEs[k + 1])


@njit(cache=True)
def _v_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, k0, b0, x0, y0, y1, pre):
    """One V-cycle from a zero guess on levels k0 … L−1: x0 ≈ A_k0⁻¹ b0; the coarser
    levels use bs[k], xs[k] (k > k0). pre: symmetric V(1,1) (forward sweep before the
    coarse correction, backward after); otherwise V(0,1), the backward sweep only."""
    L = len(Cs)
    for k in range(k0, L):
        C, S, E, SE, NE = Cs[k], Ss[k], Es[k], SEs[k], NEs[k]
        b = b0 if k == k0 else bs[k]
        x = x0 if k == k0 else xs[k]
        if k == L - 1:  # one column: the chain solve is exact
            _relax_column(C, S, E, SE, NE, cps[k], invs[k], b, x, 0, y0)
            break
        _down(C, S, E, SE, NE, cps[k], invs[k], fs[k], pws[k], pes[k], b, x, bs[k + 1], y0, y1, pre)
    for k in range(L - 2, k0 - 1, -1):
        C, S, E, SE, NE = Cs[k], Ss[k], Es[k], SEs[k], NEs[k]
        b = b0 if k == k0 else bs[k]
        x = x0 if k == k0 else xs[k]
        _up(C, S, E, SE, NE, cps[k], invs[k], fs[k], pws[k], pes[k], b, x, xs[k + 1], y0, y1, pre)


@njit(cache=True)
def _down(C, S, E, SE, NE, cp, inv, f, pw, pe, b, x, bc, y0, y1, pre):
    """From a zero guess: the pre-smoothing sweep (if pre), then the restricted residual
    into bc."""
    if not pre:  # x = 0: nothing to sweep; relax_strips_corrected never reads x unset
        _restrict(b, pw, pe, bc)
        return
    relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, False, y0, y1, True)
    _restrict_after_sweep(E, SE, NE, x, pw, pe, bc)


@njit(cache=True)
def _up(C, S, E, SE, NE, cp, inv, f, pw, pe, b, x, xc, y0, y1, pre):
    """The prolonged coarse correction, then the adjoint (backward) smoothing sweep."""
    relax_strips_corrected(C, S, E, SE, NE, cp, inv, f, b, x, xc, pw, pe, pre, y0, y1)


@njit(cache=True)
def _k_combine(C, S, E, SE, NE, b, c, v, rt):
    """First half of a two-step K-cycle: v = A c, rt = b − (c·b / c·v) v; returns
    (c·v, c·b)."""
    apply_operator(C, S, E, SE, NE, c, v)
    m, n = b.shape
    rho1 = 0.0
    a1 = 0.0
    for i in range(m):
        for j in range(n):
            rho1 += c[i, j] * v[i, j]
            a1 += c[i, j] * b[i, j]
    t = a1 / rho1
    for i in range(m):
        for j in range(n):
            rt[i, j] = b[i, j] - t * v[i, j]
    return rho1, a1


@njit(cache=True)
def _k_finish(C, S, E, SE, NE, c, v, d, w, rt, rho1, a1, x):
    """Second half: x = the A-norm-optimal combination of c and d (two flexible CG steps)."""
    apply_operator(C, S, E, SE, NE, d, w)
    m, n = c.shape
    gam = 0.0
    beta = 0.0
    a2 = 0.0
    for i in range(m):
        for j in range(n):
            gam += d[i, j] * v[i, j]
            beta += d[i, j] * w[i, j]
            a2 += d[i, j] * rt[i, j]
    rho2 = beta - gam * gam / rho1
    if rho2 <= 1e-14 * beta:  # d adds nothing new: one step
        t1, t2 = a1 / rho1, 0.0
    else:
        t1, t2 = a1 / rho1 - gam * a2 / (rho1 * rho2), a2 / rho2
    for i in range(m):
        for j in range(n):
            x[i, j] = t1 * c[i, j] + t2 * d[i, j]


class Workspace:
    """Every level's arrays for one fine-grid shape (m columns × n rows), allocated once:
    fresh large arrays cost page faults on every frame (measured: several ms per frame)."""

    def __init__(self, m: int, n: int):
        self.shape = (m, n)
        sizes = [m]
        while sizes[-1] > 1:
            sizes.append((sizes[-1] + 1) // 2)
        lists = {k: List() for k in ("C", "S", "E", "SE", "NE", "cp", "inv", "f", "pw", "pe", "b", "x")}
        for mk in sizes:
            for k in ("C", "S", "E", "SE", "NE", "pw", "pe", "b", "x"):
                lists[k].append(np.zeros((mk, n)))
            lists["cp"].append(np.zeros(n))
            lists["inv"].append(np.zeros(n))
            lists["f"].append(np.zeros((max(mk // 2, 1), n, 7)))
        self.lists = lists
        self.y0, self.y1 = np.empty(n), np.empty(n)
        self.scratch = np.empty((5, m, n + 2))  # edge weights and the weighted image (image_stencil)
        self._kscratch = {}  # level: the K-cycle's five vectors there (allocated on first use)
        self.rhs = np.empty((m, n))
        self.cg = tuple(np.empty((m, n)) for _ in range(4))  # r, z, p, Ap of conjugate gradients

    def kscratch(self, k: int) -> tuple:
        if k not in self._kscratch:
            self._kscratch[k] = tuple(np.empty(self.lists["C"][k].shape) for _ in range(5))
        return self._kscratch[k]

    def fine(self):
        """The finest level's stencil arrays (C, S, E, SE, NE) and the right-hand side."""
        L = self.lists
        return L["C"][0], L["S"][0], L["E"][0], L["SE"][0], L["NE"][0], self.rhs


class Hierarchy:
    """Every level's stencil, smoother factors and interpolation weights for one frame.

    With a Workspace whose finest stencil arrays are C … NE themselves, nothing is
    allocated or copied (the fast path); otherwise the fine stencil is copied in."""

    def __init__(self, C, S, E, SE, NE, workspace: Workspace | None = None):
        ws = workspace if workspace is not None else Workspace(*C.shape)
        L = ws.lists
        for key, arr in zip(("C", "S", "E", "SE", "NE"), (C, S, E, SE, NE)):
            if L[key][0] is not arr:
                L[key][0][:] = arr
        _setup(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"])
        self.ws = ws
        self.levels = [tuple(L[k][i] for k in ("C", "S", "E", "SE", "NE")) for i in range(len(L["C"]))]

    def v_cycle_into(self, b: np.ndarray, x: np.ndarray) -> None:
        """x = V-cycle(b): one symmetric V(1,1)-cycle from a zero guess, an SPD
        approximation of A⁻¹ b. x, b: C-contiguous (m, n) float64; b is not changed."""
        L = self.ws.lists
        _v_cycle(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"],
                 L["b"], L["x"], 0, b, x, self.ws.y0, self.ws.y1, True)

    def smooth(self, b: np.ndarray, x: np.ndarray, reverse: bool = False) -> None:
        """One block Gauss–Seidel strip sweep on the finest level, in place."""
        L, ws = self.ws.lists, self.ws
        relax_strips(L["C"][0], L["S"][0], L["E"][0], L["SE"][0], L["NE"][0], L["cp"][0], L["inv"][0], L["f"][0],
                     b, x, reverse, ws.y0, ws.y1)

    def v_cycle(self, b: np.ndarray) -> np.ndarray:
        x = np.empty_like(b)
        self.v_cycle_into(np.ascontiguousarray(b, dtype=np.float64), x)
        return x

    def k_cycle_into(self, b: np.ndarray, x: np.ndarray, k_levels: tuple = K_LEVELS, pre: bool = False) -> None:
        """x ≈ A⁻¹ b by a K-cycle of V(0,1) cycles: on every level only the backward strip
        sweep after the coarse correction (no pre-smoothing), and on the levels k_levels
        (≥ 1) the problem is solved by two flexible-CG steps preconditioned by the cycle
        from that level down (Notay & Vassilevski, Numer. Linear Algebra Appl. 15, 2008).
        Neither symmetric nor linear in b: use it inside flexible CG. pre: V(1,1) cycles
        instead (symmetric smoothing; slower to the map's accuracy but with a better
        asymptotic rate, for tight tolerances)."""
        nl = len(self.levels)
        self._cycle(0, b, x, tuple(k for k in k_levels if 1 <= k <= nl - 2), pre)

    def _cycle(self, k, b, x, k_levels, pre):
        L, ws = self.ws.lists, self.ws
        if not any(j > k for j in k_levels):
            _v_cycle(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"],
                     L["b"], L["x"], k, b, x, ws.y0, ws.y1, pre)
            return
        lv = (L["C"][k], L["S"][k], L["E"][k], L["SE"][k], L["NE"][k], L["cp"][k], L["inv"][k], L["f"][k],
              L["pw"][k], L["pe"][k])
        bc, xc = L["b"][k + 1], L["x"][k + 1]
        _down(*lv, b, x, bc, ws.y0, ws.y1, pre)
        if k + 1 in k_levels:  # two flexible CG steps on level k + 1
            c, v, d, w, rt = ws.kscratch(k + 1)
            stencil = (L["C"][k + 1], L["S"][k + 1], L["E"][k + 1], L["SE"][k + 1], L["NE"][k + 1])
            self._cycle(k + 1, bc, c, k_levels, pre)
            rho1, a1 = _k_combine(*stencil, bc, c, v, rt)
            self._cycle(k + 1, rt, d, k_levels, pre)
            _k_finish(*stencil, c, v, d, w, rt, rho1, a1, xc)
        else:
            self._cycle(k + 1, bc, xc, k_levels, pre)
        _up(*lv, b, x, xc, ws.y0, ws.y1, pre)
