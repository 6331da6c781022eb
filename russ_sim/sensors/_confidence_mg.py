"""Semicoarsening multigrid for the confidence-map Laplacian (compiled with numba).

Why hand-written: the system changes every frame (the weights are the image), is strongly
anisotropic (γ makes every non-vertical edge ~100× weaker than a vertical one) and its
coefficients jump by 10⁵ at speckle and shadow edges. General algebraic multigrid converges
on it as a CG preconditioner but slowly: `python scripts/compare_confidence.py` on three twin
frames, to the fast path's residual 1e-5, pyamg 5.4 smoothed aggregation 1.0–4.9 s setup and
48–81 iterations, 70–150x the fast path's time in the same minutes; Ruge–Stüben 145–162
iterations, about twice that again. The structured-grid scheme below (Dendy's black-box idea, coarsened in x only) is
O(N) in setup and cycle.

  * smoother: block Gauss–Seidel over two-column strips (0,1), (2,3), …, each strip's
    2-wide vertical chain solved exactly (block Thomas): the column solve handles any
    vertical anisotropy, and solving pairs of columns jointly relaxes the speckle islands
    that straddle two columns (measured on twin frames, CG iterations to 1e-6:
    single-column zebra lines 27, strips 23 at the same cost per cycle);
  * coarsening: every second column, down to one column (solved exactly);
  * interpolation: operator-dependent, by solving each odd column's chain (Schaffer);
  * coarse operators: Galerkin, Pᵀ A P, which keeps a 9-point stencil on every level;
  * the V-cycle is symmetric (forward strips before, backward after), so it
    preconditions conjugate gradients;
  * the K-cycle used by the fast path (k12_cycle, inside the compiled CG loop fcg) replaces the coarse solves
    on levels 1 and 2 by two flexible CG steps each, preconditioned by the cycle from
    that level (K_LEVELS): the coarse levels lose accuracy at every semicoarsening
    (measured: CG iterations to the error goal with an exact solve at level 1, 2, 3, 4:
    7, 8, 10, 13; the V-cycle 14), which the inner steps recover. Its cycles are V(0,1):
    no pre-smoothing, one FORWARD strip sweep after the correction (fewer iterations than
    the backward one, and in forward order the only corrected values a strip reads are at
    coarse points, so no interpolation pass: relax_strips_wave). The inner steps take
    A c and A d from the residual that sweep leaves (_k_combine_swept: nonzero on odd
    columns only) instead of applying the operator (K-cycle 0.91x, measured). Flexible CG
    outside, as this cycle is neither symmetric nor linear. Below a tolerance of 1e-6 the
    fast path uses symmetric V(1,1) cycles instead (better asymptotic rate);
  * cluster corrections after each cycle (cluster_setup, cluster_correct): the error
    that outlives the cycle sits on clusters of pixels tied to each other by edges of
    weight ≥ 5e-4 … 2e-3 and to the rest by ε-weight ones — speckle islands across a
    strip boundary, one-pixel "wires" along the diagonal edge of a shadow — whose
    constant is a near-null mode the row-preserving interpolation cannot represent. Each
    such cluster's constant is shifted by its energy-optimal amount: an aggregation
    coarse space of the clusters (2 … 2000 nodes) at two nested thresholds, solved by
    their diagonals (measured, all clusters' exact Galerkin solve: the same iterations).

  * storage: the hierarchy (every level's stencil, strip factors, interpolation weights
    and cycle vectors) is float32; the cycles stream these arrays, so halving them gives
    0.93× the time per frame (measured interleaved against float64 on 13 frames), with
    the same iteration counts and the same error against the exact map to 1e-4. The
    arithmetic on them is float32 too (float32 constants in the recurrences: numba had
    converted every load and store to float64): the sweeps' K-cycle 0.86×, the setup
    0.83×, measured alternating on twin frames, with the same iterations. The
    outer CG's operator is the finest float32 stencil in Laplacian form (apply_fine: no
    rounded diagonal, which in an earlier float32 outer operator had left an error of
    mean 0.014 / max 0.127); its dot products are summed in float64. Its vectors are
    float32 at the map's tolerances (Workspace.outer; measured on the 84 frames: the same worst mean
    and max error to 1e-4 as float64 vectors, at 0.92x the time per frame) and float64
    below 1e-6, where float32's rounding (~1e-7 of the residual) would stall CG. The
    strip factors are stored one record of eleven per block row (f[strip, row, :]), so
    the sweep's recurrence reads a row's factors at one address: with a pointer per
    coefficient its ~20 streams had spilled out of the registers (sweeps 0.7–0.8×, whole
    map 0.85×, measured alternating);
  * what the time goes to: this VM has phases in which a neighbour on the same physical
    core halves the throughput of L1/L2-resident code while latency-bound chains and
    DRAM streams keep their speed (measured with probes interleaved with the map); the
    map then takes ~1.5× its time, so the kernels are written for fewer instructions
    rather than fewer bytes.

Measured on 84 twin B-mode frames (550×375; probe pressed at random points along and
across the arm, 1–8 N, tilted up to ±0.25 rad, i.e. partly uncoupled with shadows),
against the exact map, worst frame: the previous scheme (K-cycle on level 2 only, backward
sweeps, no clusters; tol 4e-6) took 7–12 iterations and missed the accuracy goal (max
< 0.05) on 4 frames (max 0.062); this one takes 4–5 iterations (3–6 at the extremes) at tol 1e-5, mean ≤ 0.0042
/ max ≤ 0.034 (a second set of 84: mean ≤ 0.0045 / max ≤ 0.048). Iterations to max < 0.035 and mean < 0.007 on the worst of 40 frames: the
K-cycle on levels 1+2 4, on level 2 alone 7, at 1.6× the cost per cycle; without the
clusters more than 8, with one threshold level 6. Not kept: K on levels 1+3, 1+4, 1+2+3
(no faster: more iterations, or one fewer at more per cycle), zebra strip order (same count as
forward, and an interpolation pass), an offset strip pairing (1, 2), (3, 4), … as an
extra sweep (one fewer iteration on a few frames, for a sweep per cycle), a full-multigrid
start (at best one fewer iteration, for about a cycle's work more), relative strength
thresholds for the clusters (no gain), two strips solved interleaved (no gain).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.typed import List

K_LEVELS = (1, 2)  # levels whose problem is solved by two flexible CG steps (K-cycle; the fast path's k12_cycle is this)
CLUSTER_THRESHOLDS = (2e-3, 5e-4)  # edge weights that tie a cluster, level 0 and 1 (cluster_setup)
CLUSTER_MAX_SIZE = 2000  # nodes; larger clusters are the tissue itself, which the hierarchy handles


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


def _edge_exponents(image, alpha, beta, gamma, a, e):
    """Steps 1–3 of confidence.edge_weights: e[k, c, i] = −β·s for the edges of image node
    (i, c): k = 0 down, 1 right, 2 down-right, 3 (i, c+1)–(i+1, c). `a` is (W, H) scratch
    (the weighted image, transposed). image: any real dtype (a uint8 B-mode is read as it
    is, without a float64 copy), its values taken as float64. The extrema are numpy's:
    numba leaves a max reduction in a loop scalar (measured: the differences pass 0.80 ms
    with the maxima in it, 0.16 ms without, plus 0.17 ms for numpy's maxima after)."""
    lo = float(image.min())
    hi = float(image.max())
    _edge_differences(image, alpha, lo, 1.0 / (hi - lo) if hi > lo else 0.0, a, e)
    _edge_scale(e, float(e[0].max()), float(e[1:].max()), beta, gamma)


@njit(cache=True)
def _edge_differences(image, alpha, lo, scale, a, e):
    """The weighted image a (transposed) and the absolute differences across each edge."""
    H, W = image.shape
    step = 1.0 / (H - 1)
    for i in range(H):
        att = 1.0 - np.exp(-alpha * (i * step))
        for c in range(W):
            a[c, i] = ((np.float64(image[i, c]) - lo) * scale) * att
    # the entries of no edge (last row, last column): never read, zeroed so that the
    # exponential of the whole array meets no garbage (and the maxima no stale value)
    for c in range(W):
        e[0, c, H - 1] = 0.0
        e[2, c, H - 1] = 0.0
        e[3, c, H - 1] = 0.0
    for k in range(1, 4):
        for i in range(H):
            e[k, W - 1, i] = 0.0
    for c in range(W):
        for i in range(H - 1):
            e[0, c, i] = abs(a[c, i + 1] - a[c, i])
        if c + 1 < W:
            for i in range(H):
                e[1, c, i] = abs(a[c + 1, i] - a[c, i])
            for i in range(H - 1):
                e[2, c, i] = abs(a[c + 1, i + 1] - a[c, i])
                e[3, c, i] = abs(a[c, i + 1] - a[c + 1, i])


@njit(cache=True)
def _edge_scale(e, vmax, dmax, beta, gamma):
    """The two normalisations and γ of the reference code, then −β·s (vmax, dmax: the
    largest vertical and non-vertical difference)."""
    W = e.shape[1]
    H = e.shape[2]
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
def _assemble(e, eps, C, S, E, SE, NE, b, G):
    """fine_stencil from the edge weights e[k, c, i] − eps (layout of _edge_exponents),
    node by node (each node's eight weights summed in float64 whatever the arrays'
    dtype), plus G (W, 2): the weights of the first and last unseeded rows to their seeds,
    for the outer operator in Laplacian form (apply_fine)."""
    W = e.shape[1]
    H = e.shape[2]
    n = H - 2
    for c in range(W):
        left = c > 0
        right = c < W - 1
        for r in range(n):
            i = r + 1  # image row
            up = e[0, c, i - 1] + eps
            down = e[0, c, i] + eps
            d = up + down
            if left:
                d += (e[1, c - 1, i] + eps) + (e[2, c - 1, i - 1] + eps) + (e[3, c - 1, i] + eps)
            wr = wdr = wur = 0.0
            if right:
                wr = e[1, c, i] + eps
                wdr = e[2, c, i] + eps  # (i, c)–(i+1, c+1)
                wur = e[3, c, i - 1] + eps  # (i−1, c+1)–(i, c)
                d += wr + wdr + wur
            C[c, r] = d
            S[c, r] = down if r < n - 1 else 0.0
            E[c, r] = wr
            SE[c, r] = wdr if r < n - 1 else 0.0
            NE[c, r] = wur if r > 0 else 0.0
        top = e[0, c, 0] + eps
        bottom = e[0, c, H - 2] + eps
        if left:
            top += e[2, c - 1, 0] + eps
            bottom += e[3, c - 1, H - 2] + eps
        if right:
            top += e[3, c, 0] + eps
            bottom += e[2, c, H - 2] + eps
        b[c, 0] = top
        for r in range(1, n):
            b[c, r] = 0.0
        G[c, 0] = top
        G[c, 1] = bottom


def image_stencil(image, alpha, beta, gamma, eps, C, S, E, SE, NE, b, e, G=None):
    """Steps 1–4 of confidence.edge_weights fused with fine_stencil, written into the given
    (W, H−2) arrays; `e` is (5, W, H) scratch. Same numbers as
    fine_stencil(*confidence.edge_weights(image)) up to rounding. The exponentials are
    numpy's (vectorised: 6× numba's scalar exp, measured)."""
    _edge_exponents(image, alpha, beta, gamma, e[4], e[:4])
    np.exp(e[:4], out=e[:4])
    _assemble(e[:4], eps, C, S, E, SE, NE, b, np.empty((C.shape[0], 2)) if G is None else G)


def weights_stencil(w, C, S, E, SE, NE, b, G):
    """fine_stencil of confidence.EdgeWeights written into the given arrays, with the seed
    weights G as image_stencil (through the same assembly)."""
    H, W = w.vertical.shape[0] + 1, w.vertical.shape[1]
    e = np.zeros((4, W, H))
    e[0, :, :H - 1] = w.vertical.T
    e[1, :W - 1, :] = w.horizontal.T
    e[2, :W - 1, :H - 1] = w.diag_down_right.T
    e[3, :W - 1, :H - 1] = w.diag_down_left.T
    _assemble(e, 0.0, C, S, E, SE, NE, b, G)


@njit(cache=True, error_model="numpy")  # no zero-division checks in the loop
def line_factor(C, S, c, cp, inv):
    """Thomas factors of column c's tridiagonal chain (diag C, off-diagonal −S) into cp, inv."""
    n = C.shape[1]
    inv[0] = 1.0 / C[c, 0]
    cp[0] = -S[c, 0] * inv[0]
    for r in range(1, n):
        inv[r] = 1.0 / (C[c, r] + S[c, r - 1] * cp[r - 1])
        cp[r] = -S[c, r] * inv[r]


STRIP_RECORD = 11  # coefficients per block row of strip_factor_into (contiguous per row)


@njit(cache=True, inline="always", error_model="numpy")
def _factor_row(fj, r, d00, d01, d11, l00, l01, l10, l11, u00, u01, u10, u11, g00, g01, g10, g11, one):
    """One block row r of strip_factor_into into fj (the strip's f): D_r (d00, d01, d11),
    the couplings L_r and U_r (zero where there is no row), G of the row before; returns
    this row's G."""
    d00 -= l00 * g00 + l01 * g10
    d01 -= l00 * g01 + l01 * g11
    d11 -= l10 * g01 + l11 * g11
    inv_det = one / (d00 * d11 - d01 * d01)
    a00 = d11 * inv_det
    a01 = -d01 * inv_det
    a11 = d00 * inv_det
    fr = fj[r]
    fr[0] = a00
    fr[1] = a01
    fr[2] = a11
    fr[3] = -(a00 * l00 + a01 * l10)
    fr[4] = -(a00 * l01 + a01 * l11)
    fr[5] = -(a01 * l00 + a11 * l10)
    fr[6] = -(a01 * l01 + a11 * l11)
    g00 = a00 * u00 + a01 * u10
    g01 = a00 * u01 + a01 * u11
    g10 = a01 * u00 + a11 * u10
    g11 = a01 * u01 + a11 * u11
    fr[7] = g00
    fr[8] = g01
    fr[9] = g10
    fr[10] = g11
    return g00, g01, g10, g11


@njit(cache=True, error_model="numpy")  # no zero-division checks in the loop
def strip_factor_into(C, S, E, SE, NE, f):
    """Block-Thomas factors of the two-column strips (c, c+1), c = 0, 2, 4, …, as
    f[c // 2, r, 0:11] (per strip and block row, a record of eleven coefficients). Even strips are
    eliminated top to bottom (LU), odd strips bottom to top (UL): in a forward sweep the
    back substitution of one strip then runs in the same direction as the elimination of
    the next, which reads its results, so the two recurrences overlap (relax_strips_wave).

    Unknowns per row u_r = (x[c, r], x[c+1, r]); D_r = [[C_c, −E], [−E, C_c+1]]; the
    coupling to the row before in elimination order (r−1 for LU, r+1 for UL) is L_r, to
    the row after U_r = L_{after}ᵀ. Stores Dp_r⁻¹ (symmetric: a00, a01, a11),
    M_r = −Dp_r⁻¹ L_r (m00 … m11) and G_r = Dp_r⁻¹ U_r (g00 … g11); with M_r stored, the
    solve's elimination y_r = Dp_r⁻¹ s_r + M_r y_before is two multiply-adds deep per row
    instead of four. A pair of strips per pass, each with its own variables: each
    recurrence (a division per row) is latency-bound, and the two chains overlap only if
    no value is selected between them (measured: a select per row between the strips'
    G made the pass 2.6x slower). A row is one inlined helper (_factor_row: the same time
    as the two rows written out, 0.99–1.04x, measured with float32 arithmetic). The
    constants are float32, so on float32 arrays (the fast path) the recurrences run in
    float32: 0.58x the time of float64 arithmetic, factors within 1.4e-3 of it, and the
    same iterations and worst errors on 84 twin frames (measured); on float64 arrays
    numba unifies them to float64."""
    m, n = C.shape
    nb = m // 2
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for j0 in range(0, nb, 2):
        ja = j0  # LU
        jb = j0 + 1  # UL (if it exists)
        two = jb < nb
        ca = 2 * ja
        cb = 2 * jb
        fa = f[ja]
        fb = f[jb] if two else f[ja]
        ga00 = ga01 = ga10 = ga11 = zero  # G of the row before, strip ja …
        gb00 = gb01 = gb10 = gb11 = zero  # … and strip jb
        for t in range(n):
            first = t > 0  # a row before in elimination order
            last = t < n - 1  # a row after
            ra = t
            ga00, ga01, ga10, ga11 = _factor_row(
                fa, ra, C[ca, ra], -E[ca, ra], C[ca + 1, ra],
                -S[ca, ra - 1] if first else zero, -NE[ca, ra] if first else zero,
                -SE[ca, ra - 1] if first else zero, -S[ca + 1, ra - 1] if first else zero,
                -S[ca, ra] if last else zero, -SE[ca, ra] if last else zero,
                -NE[ca, ra + 1] if last else zero, -S[ca + 1, ra] if last else zero,
                ga00, ga01, ga10, ga11, one)
            if not two:
                continue
            rb = n - 1 - t
            gb00, gb01, gb10, gb11 = _factor_row(
                fb, rb, C[cb, rb], -E[cb, rb], C[cb + 1, rb],
                -S[cb, rb] if first else zero, -SE[cb, rb] if first else zero,
                -NE[cb, rb + 1] if first else zero, -S[cb + 1, rb] if first else zero,
                -S[cb, rb - 1] if last else zero, -NE[cb, rb] if last else zero,
                -SE[cb, rb - 1] if last else zero, -S[cb + 1, rb - 1] if last else zero,
                gb00, gb01, gb10, gb11, one)


def strip_factor(C, S, E, SE, NE):
    f = np.empty((max(C.shape[0] // 2, 1), C.shape[1], STRIP_RECORD))
    strip_factor_into(C, S, E, SE, NE, f)
    return f


@njit(cache=True, fastmath={"contract"})  # fused multiply-adds
def _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1, fresh=False):
    """Exact joint solve of columns c and c+1 (c even) with columns c−1 and c+2 held
    (fresh: column c+2 is taken as 0 and not read); strip c // 2 even: eliminated
    downwards, odd: upwards, as factored (strip_factor_into).

    In three passes: s = b + the held neighbours' couplings for all rows (independent
    rows: vectorised), then the elimination y_r = Dp_r⁻¹ s_r + M_r y_before and the back
    substitution (_eliminate, _substitute_last), which carry the previous row in
    registers (both are latency-bound; a store-to-load round trip per row would lengthen
    them) and read each row's record of factors at one address."""
    m, n = C.shape
    j = c // 2
    fj = f[j]
    b0 = b[c]
    b1 = b[c + 1]
    for r in range(n):
        y0[r] = b0[r]
        y1[r] = b1[r]
    if c > 0:
        xl = x[c - 1]
        El = E[c - 1]
        SEl = SE[c - 1]
        NEl = NE[c - 1]
        for r in range(1, n - 1):
            y0[r] += El[r] * xl[r] + SEl[r - 1] * xl[r - 1] + NEl[r + 1] * xl[r + 1]
        y0[0] += El[0] * xl[0]
        if n > 1:
            y0[0] += NEl[1] * xl[1]
            y0[n - 1] += El[n - 1] * xl[n - 1] + SEl[n - 2] * xl[n - 2]
    if c + 2 < m and not fresh:
        xr = x[c + 2]
        Er = E[c + 1]
        SEr = SE[c + 1]
        NEr = NE[c + 1]
        for r in range(1, n - 1):
            y1[r] += Er[r] * xr[r] + SEr[r] * xr[r + 1] + NEr[r] * xr[r - 1]
        y1[0] += Er[0] * xr[0]
        if n > 1:
            y1[0] += SEr[0] * xr[1]
            y1[n - 1] += Er[n - 1] * xr[n - 1] + NEr[n - 1] * xr[n - 2]
    down = j % 2 == 0  # LU: eliminate downwards, substitute upwards; UL: the mirror image
    _eliminate(fj, y0, y1, n, down)
    _substitute_last(fj, x[c], x[c + 1], y0, y1, down, n)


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


@njit(cache=True, fastmath={"contract"})  # fused multiply-adds
def _strip_rhs(E, SE, NE, b, x, c, t0, t1, right):
    """s = b plus the right neighbour's coupling (if right) for strip (c, c+1), into
    t0, t1; the left neighbour's is added during the elimination (relax_strips_wave)."""
    n = b.shape[1]
    b0 = b[c]
    b1 = b[c + 1]
    for r in range(n):
        t0[r] = b0[r]
    if right:
        xr = x[c + 2]
        Er = E[c + 1]
        SEr = SE[c + 1]
        NEr = NE[c + 1]
        t1[0] = b1[0] + Er[0] * xr[0]
        if n > 1:
            t1[0] += SEr[0] * xr[1]
            t1[n - 1] = b1[n - 1] + Er[n - 1] * xr[n - 1] + NEr[n - 1] * xr[n - 2]
        for r in range(1, n - 1):
            t1[r] = b1[r] + Er[r] * xr[r] + SEr[r] * xr[r + 1] + NEr[r] * xr[r - 1]
    else:
        for r in range(n):
            t1[r] = b1[r]


@njit(cache=True, fastmath={"contract"})
def _eliminate(fq, t0, t1, n, down):
    """Elimination of a strip with no left coupling to add (down: LU, top to bottom; else
    UL): t = its s in, y_r = Dp_r⁻¹ s_r + M_r y_before out."""
    r = 0 if down else n - 1
    step = 1 if down else -1
    s0 = t0[r]
    s1 = t1[r]
    fr = fq[r]
    q0 = fr[0] * s0 + fr[1] * s1  # M = 0 on the first row eliminated
    q1 = fr[1] * s0 + fr[2] * s1
    t0[r] = q0
    t1[r] = q1
    for _ in range(n - 1):
        r += step
        fr = fq[r]
        s0 = t0[r]
        s1 = t1[r]
        q0, q1 = (fr[0] * s0 + fr[1] * s1 + fr[3] * q0 + fr[4] * q1,
                  fr[1] * s0 + fr[2] * s1 + fr[5] * q0 + fr[6] * q1)
        t0[r] = q0
        t1[r] = q1


@njit(cache=True, fastmath={"contract"})
def _substitute_last(fp, x0, x1, y0, y1, up, n):
    """Back substitution of a strip after its elimination (up: an LU strip, substituted
    from the bottom row up; else UL, from the top down) into columns x0, x1; in a wave
    sweep, of the last strip, which has no next one to overlap with."""
    r = n - 1 if up else 0
    step = -1 if up else 1
    p0 = y0[r]
    p1 = y1[r]
    x0[r] = p0
    x1[r] = p1
    for _ in range(n - 1):
        r += step
        fr = fp[r]
        p0, p1 = y0[r] - fr[7] * p0 - fr[8] * p1, y1[r] - fr[9] * p0 - fr[10] * p1
        x0[r] = p0
        x1[r] = p1


@njit(cache=True, fastmath={"contract"}, inline="always")
def _sweep_pair(E, SE, NE, fp, fq, x, yp0, yp1, yq0, yq1, c, n, d):
    """Strip P = (c−2, c−1)'s back substitution overlapped with strip Q = (c, c+1)'s
    elimination, which reads P's new column c−1 (in registers, as it is formed). P was
    eliminated in the opposite direction to Q (strip_factor_into), so both recurrences
    run the same way d (+1: down, for an LU Q; −1: up, for a UL one), two independent
    chains at once: Q at row r needs P's rows r − d … r + d, i.e. P one row ahead. yq: Q's s without
    the left coupling (_strip_rhs); fp, fq: the strips' factors, one record per row (a
    pointer each: the loop's ~12 streams then fit the registers; with a pointer per
    coefficient they spilled, measured: the sweep 0.7–0.8×). The first and last rows are
    peeled off, so the loop has no branch. Needs n ≥ 2."""
    xp0 = x[c - 2]
    xp1 = x[c - 1]
    El = E[c - 1]
    up = d < 0
    r = n - 1 if up else 0  # the first row of both
    behind = NE[c - 1] if up else SE[c - 1]  # Q's row r to P's row r − d (formed a step before) …
    ahead = SE[c - 1] if up else NE[c - 1]  # … and to P's row r + d (formed in this step)
    p0 = yp0[r]
    p1 = yp1[r]
    xp0[r] = p0
    xp1[r] = p1
    cur = p1  # column c−1 at row r
    fr = fp[r + d]  # P's next row, for Q's first (which it eliminates with M = 0)
    p0, p1 = yp0[r + d] - fr[7] * p0 - fr[8] * p1, yp1[r + d] - fr[9] * p0 - fr[10] * p1
    xp0[r + d] = p0
    xp1[r + d] = p1
    s0 = yq0[r] + El[r] * cur + ahead[r + d] * p1
    s1 = yq1[r]
    g = fq[r]
    q0 = g[0] * s0 + g[1] * s1
    q1 = g[1] * s0 + g[2] * s1
    yq0[r] = q0
    yq1[r] = q1
    old = cur  # column c−1 at row r − d
    cur = p1
    for _ in range(n - 2):
        r += d
        fr = fp[r + d]  # P's row r + d
        p0, p1 = yp0[r + d] - fr[7] * p0 - fr[8] * p1, yp1[r + d] - fr[9] * p0 - fr[10] * p1
        xp0[r + d] = p0
        xp1[r + d] = p1
        s0 = yq0[r] + El[r] * cur + behind[r - d] * old + ahead[r + d] * p1
        s1 = yq1[r]
        g = fq[r]
        t0 = g[0] * s0 + g[1] * s1
        t1 = g[1] * s0 + g[2] * s1
        t0 = t0 + g[3] * q0  # one multiply-add after another: two deep on q
        t0 = t0 + g[4] * q1
        t1 = t1 + g[5] * q0
        t1 = t1 + g[6] * q1
        yq0[r] = t0
        yq1[r] = t1
        q0 = t0
        q1 = t1
        old = cur
        cur = p1
    r += d  # Q's last row: P is complete
    s0 = yq0[r] + El[r] * cur + behind[r - d] * old
    s1 = yq1[r]
    g = fq[r]
    yq0[r] = g[0] * s0 + g[1] * s1 + g[3] * q0 + g[4] * q1
    yq1[r] = g[1] * s0 + g[2] * s1 + g[5] * q0 + g[6] * q1


@njit(cache=True, fastmath={"contract"})
def _substitute_and_eliminate(E, SE, NE, fp, fq, x, yp0, yp1, yq0, yq1, c, n):
    """_sweep_pair in the direction of strip Q = (c, c+1): up if Q is UL (P, LU,
    substitutes upwards), down otherwise. Each branch inlines it with a constant d, so
    its loop compiles with constant strides (with d a runtime value: 1.52×, measured)."""
    if (c // 2) % 2 == 1:
        _sweep_pair(E, SE, NE, fp, fq, x, yp0, yp1, yq0, yq1, c, n, -1)
    else:
        _sweep_pair(E, SE, NE, fp, fq, x, yp0, yp1, yq0, yq1, c, n, 1)


@njit(cache=True)
def relax_strips_wave(C, S, E, SE, NE, cp, inv, f, b, x, xc, add, y0, y1):
    """The FORWARD strip sweep after the coarse correction x (+)= P xc, without the
    prolongation pass: in forward order a block's left neighbour (odd) is already relaxed,
    so the only corrected values ever read are those of its right neighbour, an even
    column, i.e. a coarse point, where P is the identity: one column copy per block and no
    interpolation weights. add: x holds a pre-smoothed iterate (x += P xc); otherwise x
    was 0 (x = P xc) and need not be set. Each strip's back substitution is overlapped with
    the next strip's elimination (_substitute_and_eliminate): block Gauss–Seidel as
    relax_strips does it, to rounding, in 0.89–0.95× the time of the same sweep without
    the overlap on a twin frame's levels 0–3 (measured; the
    sweep is as much bound by its loads as by its recurrences). y0, y1: scratch of at
    least 2n (two strips' vectors)."""
    m, n = C.shape
    nb = m // 2  # two-column strips; an odd last column is solved alone
    if y0.shape[0] < 2 * n or y1.shape[0] < 2 * n:
        raise ValueError("relax_strips_wave needs scratch vectors of at least 2n")
    if nb == 0:
        _relax_column(C, S, E, SE, NE, cp, inv, b, x, 0, y0)
        return
    for j in range(nb):
        c = 2 * j
        if c + 2 < m:
            for r in range(n):
                x[c + 2, r] = x[c + 2, r] + xc[j + 1, r] if add else xc[j + 1, r]
        if n < 2:  # no row to overlap: strip by strip
            _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1)
            continue
        o = (j % 2) * n
        t0 = y0[o:o + n]
        t1 = y1[o:o + n]
        _strip_rhs(E, SE, NE, b, x, c, t0, t1, c + 2 < m)
        if j == 0:
            _eliminate(f[0], t0, t1, n, True)
        else:
            op = n - o
            _substitute_and_eliminate(E, SE, NE, f[j - 1], f[j], x, y0[op:op + n], y1[op:op + n], t0, t1, c, n)
    if n >= 2:
        o = ((nb - 1) % 2) * n
        c = 2 * (nb - 1)
        _substitute_last(f[nb - 1], x[c], x[c + 1], y0[o:o + n], y1[o:o + n], (nb - 1) % 2 == 0, n)
    if m % 2 == 1:
        _relax_column(C, S, E, SE, NE, cp, inv, b, x, m - 1, y0)


@njit(cache=True, fastmath={"reassoc", "contract"}, inline="always")
def _apply_column(C, S, E, SE, NE, x, out, c, m, n):
    """Column c of out = A x: one branch-free loop over the inner rows with every
    neighbour term in it (each array read once, out written once), the two end rows
    apart."""
    Cc = C[c]
    Sc = S[c]
    xc = x[c]
    oc = out[c]
    if n == 1:
        v = Cc[0] * xc[0]
        if c > 0:
            v -= E[c - 1, 0] * x[c - 1, 0]
        if c < m - 1:
            v -= E[c, 0] * x[c + 1, 0]
        oc[0] = v
        return
    if 0 < c < m - 1:
        El = E[c - 1]
        SEl = SE[c - 1]
        NEl = NE[c - 1]
        xl = x[c - 1]
        Er = E[c]
        SEr = SE[c]
        NEr = NE[c]
        xr = x[c + 1]
        for r in range(1, n - 1):
            oc[r] = (Cc[r] * xc[r] - Sc[r - 1] * xc[r - 1] - Sc[r] * xc[r + 1]
                     - El[r] * xl[r] - SEl[r - 1] * xl[r - 1] - NEl[r + 1] * xl[r + 1]
                     - Er[r] * xr[r] - SEr[r] * xr[r + 1] - NEr[r] * xr[r - 1])
    elif c > 0:  # the last column (its own E, SE, NE are 0)
        El = E[c - 1]
        SEl = SE[c - 1]
        NEl = NE[c - 1]
        xl = x[c - 1]
        for r in range(1, n - 1):
            oc[r] = (Cc[r] * xc[r] - Sc[r - 1] * xc[r - 1] - Sc[r] * xc[r + 1]
                     - El[r] * xl[r] - SEl[r - 1] * xl[r - 1] - NEl[r + 1] * xl[r + 1])
    elif c < m - 1:  # the first column
        Er = E[c]
        SEr = SE[c]
        NEr = NE[c]
        xr = x[c + 1]
        for r in range(1, n - 1):
            oc[r] = (Cc[r] * xc[r] - Sc[r - 1] * xc[r - 1] - Sc[r] * xc[r + 1]
                     - Er[r] * xr[r] - SEr[r] * xr[r + 1] - NEr[r] * xr[r - 1])
    else:  # a single column
        for r in range(1, n - 1):
            oc[r] = Cc[r] * xc[r] - Sc[r - 1] * xc[r - 1] - Sc[r] * xc[r + 1]
    # rows 0 and n − 1 (NE[·, 0] and S, SE[·, n − 1] are 0 but their neighbours are not there)
    v0 = Cc[0] * xc[0] - Sc[0] * xc[1]
    v1 = Cc[n - 1] * xc[n - 1] - Sc[n - 2] * xc[n - 2]
    if c > 0:
        v0 -= E[c - 1, 0] * x[c - 1, 0] + NE[c - 1, 1] * x[c - 1, 1]
        v1 -= E[c - 1, n - 1] * x[c - 1, n - 1] + SE[c - 1, n - 2] * x[c - 1, n - 2]
    if c < m - 1:
        v0 -= E[c, 0] * x[c + 1, 0] + SE[c, 0] * x[c + 1, 1]
        v1 -= E[c, n - 1] * x[c + 1, n - 1] + NE[c, n - 1] * x[c + 1, n - 2]
    oc[0] = v0
    oc[n - 1] = v1


@njit(cache=True, fastmath={"reassoc", "contract"})  # the dots are reductions: reassoc lets them vectorise
def _apply(C, S, E, SE, NE, x, out, want_dot, u=None, v=None):
    """out = A x for the 9-point stencil; returns (x·out, x·u, x·v) if want_dot (same
    pass; u, v optional, their products 0 if not given). Column by column, with one
    branch-free loop over a column's inner rows (_apply_column): it vectorises (2.3-2.8x
    faster than one loop with the edge tests inside on the float32 levels, measured)."""
    m, n = C.shape
    dot = 0.0
    du = 0.0
    dv = 0.0
    for c in range(m):
        _apply_column(C, S, E, SE, NE, x, out, c, m, n)
        if want_dot:
            xc = x[c]
            oc = out[c]
            for r in range(n):
                dot += xc[r] * oc[r]
            if u is not None:
                uc = u[c]
                for r in range(n):
                    du += xc[r] * uc[r]
            if v is not None:
                vc = v[c]
                for r in range(n):
                    dv += xc[r] * vc[r]
    return dot, du, dv


@njit(cache=True, fastmath={"reassoc", "contract"})  # the dot is a reduction: reassoc lets it vectorise
def apply_fine(S, E, SE, NE, G, x, out):
    """out = A x for the fine operator in Laplacian form, Σ_j w_ij (x_i − x_j) + G_i x_i
    (G: the first and last rows' seed weights, _assemble); returns x·out. It needs no
    diagonal: the operator is exactly the Laplacian of the stored weights, so they can be
    float32 (relative rounding 6e-8) with x and out in float64, where a rounded diagonal
    would ground every node by ~1e-7 against ε-weight (1e-5) links."""
    m, n = S.shape
    dot = 0.0
    for c in range(m):
        Sc = S[c]
        xc = x[c]
        oc = out[c]
        if n == 1:
            v = (G[c, 0] + G[c, 1]) * xc[0]
            if c > 0:
                v += E[c - 1, 0] * (xc[0] - x[c - 1, 0])
            if c < m - 1:
                v += E[c, 0] * (xc[0] - x[c + 1, 0])
            oc[0] = v
            dot += xc[0] * v
            continue
        for r in range(1, n - 1):
            xr0 = xc[r]
            oc[r] = Sc[r - 1] * (xr0 - xc[r - 1]) + Sc[r] * (xr0 - xc[r + 1])
        v0 = G[c, 0] * xc[0] + Sc[0] * (xc[0] - xc[1])
        v1 = G[c, 1] * xc[n - 1] + Sc[n - 2] * (xc[n - 1] - xc[n - 2])
        if c > 0:
            El = E[c - 1]
            SEl = SE[c - 1]
            NEl = NE[c - 1]
            xl = x[c - 1]
            for r in range(1, n - 1):
                xr0 = xc[r]
                oc[r] += El[r] * (xr0 - xl[r]) + SEl[r - 1] * (xr0 - xl[r - 1]) + NEl[r + 1] * (xr0 - xl[r + 1])
            v0 += El[0] * (xc[0] - xl[0]) + NEl[1] * (xc[0] - xl[1])
            v1 += El[n - 1] * (xc[n - 1] - xl[n - 1]) + SEl[n - 2] * (xc[n - 1] - xl[n - 2])
        if c < m - 1:
            Er = E[c]
            SEr = SE[c]
            NEr = NE[c]
            xr = x[c + 1]
            for r in range(1, n - 1):
                xr0 = xc[r]
                oc[r] += Er[r] * (xr0 - xr[r]) + SEr[r] * (xr0 - xr[r + 1]) + NEr[r] * (xr0 - xr[r - 1])
            v0 += Er[0] * (xc[0] - xr[0]) + SEr[0] * (xc[0] - xr[1])
            v1 += Er[n - 1] * (xc[n - 1] - xr[n - 1]) + NEr[n - 1] * (xc[n - 1] - xr[n - 2])
        oc[0] = v0
        oc[n - 1] = v1
        for r in range(n):
            dot += xc[r] * oc[r]
    return dot


@njit(cache=True)
def residual_fine(S, E, SE, NE, G, b, x, out):
    """out = b − A x with the fine operator in Laplacian form (apply_fine)."""
    apply_fine(S, E, SE, NE, G, x, out)
    m, n = S.shape
    for c in range(m):
        for r in range(n):
            out[c, r] = b[c, r] - out[c, r]


@njit(cache=True)
def apply_operator(C, S, E, SE, NE, x, out):
    """out = A x for the 9-point stencil."""
    _apply(C, S, E, SE, NE, x, out, False)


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
    is interpolated exactly next to the seeded rows too. In the arrays' dtype (float32
    constants: as strip_factor_into; the same iterations on 84 twin frames).
    """
    m, n = C.shape
    cp = np.empty((2, n), C.dtype)
    one = np.float32(1.0)
    zero = np.float32(0.0)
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
            east = zero
            if i < m - 1:
                east = E[i, r] + SE[i, r] + NE[i, r]
            pw[i, r] = west
            pe[i, r] = east
    # Thomas on tridiag(−S, west + east + vertical links, −S), two right-hand sides; two
    # odd columns per pass, each with its own variables (the recurrences are latency-bound,
    # a division per row; values carried in registers, not re-read from the arrays)
    for ia in range(1, m, 4):
        ib = ia + 2
        two = ib < m
        cpa = pwa = pea = zero  # the previous row's cp, pw, pe: column ia …
        cpb = pwb = peb = zero  # … and column ib
        for r in range(n):
            s_up = S[ia, r - 1] if r > 0 else zero
            d = pw[ia, r] + pe[ia, r] + S[ia, r] + s_up + s_up * cpa
            inv = one / d
            pwa = (pw[ia, r] + s_up * pwa) * inv
            pea = (pe[ia, r] + s_up * pea) * inv
            pw[ia, r] = pwa
            pe[ia, r] = pea
            cpa = -S[ia, r] * inv
            cp[0, r] = cpa
            if two:
                s_up = S[ib, r - 1] if r > 0 else zero
                d = pw[ib, r] + pe[ib, r] + S[ib, r] + s_up + s_up * cpb
                inv = one / d
                pwb = (pw[ib, r] + s_up * pwb) * inv
                peb = (pe[ib, r] + s_up * peb) * inv
                pw[ib, r] = pwb
                pe[ib, r] = peb
                cpb = -S[ib, r] * inv
                cp[1, r] = cpb
        for r in range(n - 2, -1, -1):
            pwa = pw[ia, r] - cp[0, r] * pwa
            pea = pe[ia, r] - cp[0, r] * pea
            pw[ia, r] = pwa
            pe[ia, r] = pea
            if two:
                pwb = pw[ib, r] - cp[1, r] * pwb
                peb = pe[ib, r] - cp[1, r] * peb
                pw[ib, r] = pwb
                pe[ib, r] = peb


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


@njit(cache=True, fastmath={"contract"})
def galerkin_into(C, S, E, SE, NE, pw, pe, Cc, Sc, Ec, SEc, NEc):
    """Pᵀ A P on the coarse grid of columns 0, 2, 4, … (a 9-point stencil again).

    P keeps rows: coarse column J is fine column 2J with weight 1 and the odd columns
    2J ∓ 1 with a(r) = pe[2J−1, r], b(r) = pw[2J+1, r] (interpolation_weights). Written
    out per coarse node (one vectorised loop over the rows of each coarse column; the
    products of the 9-point stencil with P's three columns, term by term):
      C_J  = a² C_{2J−1} + C_{2J} + b² C_{2J+1} − 2a E_{2J−1} − 2b E_{2J}
      S_J  = a a⁺ S_{2J−1} + S_{2J} + b b⁺ S_{2J+1} + a SE_{2J−1} + a⁺ NE⁺_{2J−1} + b⁺ SE_{2J} + b NE⁺_{2J}
      E_J  = p_e E_{2J} + p_w E_{2J+1} − p_w p_e C_{2J+1}
      SE_J = p_e⁺ SE_{2J} + p_w p_e⁺ S_{2J+1} + p_w SE_{2J+1}
      NE_J = p_e⁻ NE_{2J} + p_w p_e⁻ S⁻_{2J+1} + p_w NE_{2J+1}
    In the arrays' dtype (float32 constants, as strip_factor_into: the same iterations on
    the 84 frames).
    (⁺, ⁻: at row r ± 1; p_w, p_e: column 2J+1's weights; stored as positive weights,
    A = C − couplings)."""
    m, n = C.shape
    mc = (m + 1) // 2
    two = np.float32(2.0)
    for J in range(mc):
        c = 2 * J
        Cc_ = Cc[J]
        Sc_ = Sc[J]
        Ec_ = Ec[J]
        SEc_ = SEc[J]
        NEc_ = NEc[J]
        C0 = C[c]
        S0 = S[c]
        for r in range(n):
            Cc_[r] = C0[r]
            Sc_[r] = S0[r]
            Ec_[r] = 0.0
            SEc_[r] = 0.0
            NEc_[r] = 0.0
        if c > 0:  # the odd column to the left, weight a = pe[c − 1]
            a = pe[c - 1]
            Cl = C[c - 1]
            Sl = S[c - 1]
            El = E[c - 1]
            SEl = SE[c - 1]
            NEl = NE[c - 1]
            for r in range(n - 1):
                Sc_[r] += a[r] * a[r + 1] * Sl[r] + a[r] * SEl[r] + a[r + 1] * NEl[r + 1]
            for r in range(n):
                Cc_[r] += a[r] * (a[r] * Cl[r] - two * El[r])
        if c + 1 < m:  # the odd column to the right: b = pw[c + 1] here, pe[c + 1] for J + 1
            b = pw[c + 1]
            e = pe[c + 1]
            Cr = C[c + 1]
            Sr = S[c + 1]
            Er = E[c + 1]
            SEr = SE[c + 1]
            NEr = NE[c + 1]
            E0 = E[c]
            SE0 = SE[c]
            NE0 = NE[c]
            for r in range(n - 1):
                Sc_[r] += b[r] * b[r + 1] * Sr[r] + b[r + 1] * SE0[r] + b[r] * NE0[r + 1]
                SEc_[r] = e[r + 1] * (SE0[r] + b[r] * Sr[r]) + b[r] * SEr[r]
            for r in range(1, n):
                NEc_[r] = e[r - 1] * (NE0[r] + b[r] * Sr[r - 1]) + b[r] * NEr[r]
            for r in range(n):
                Cc_[r] += b[r] * (b[r] * Cr[r] - two * E0[r])
                Ec_[r] = e[r] * (E0[r] - b[r] * Cr[r]) + b[r] * Er[r]
        Sc_[n - 1] = 0.0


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


@njit  # not cached: its cached object code computed other roundings than the same function compiled in-process (tests/test_reproducibility.py)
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
    coarse correction, backward after); otherwise V(0,1), the forward sweep after only."""
    L = len(Cs)
    # level k0 is written out: b0, x0 may have another dtype than the lists (float64
    # outer vectors, float32 hierarchy), and numba cannot hold both in one variable
    if k0 == L - 1:  # one column: the chain solve is exact
        _relax_column(Cs[k0], Ss[k0], Es[k0], SEs[k0], NEs[k0], cps[k0], invs[k0], b0, x0, 0, y0)
        return
    _down(Cs[k0], Ss[k0], Es[k0], SEs[k0], NEs[k0], cps[k0], invs[k0], fs[k0], pws[k0], pes[k0], b0, x0, bs[k0 + 1],
          y0, y1, pre)
    for k in range(k0 + 1, L):
        C, S, E, SE, NE = Cs[k], Ss[k], Es[k], SEs[k], NEs[k]
        if k == L - 1:
            _relax_column(C, S, E, SE, NE, cps[k], invs[k], bs[k], xs[k], 0, y0)
            break
        _down(C, S, E, SE, NE, cps[k], invs[k], fs[k], pws[k], pes[k], bs[k], xs[k], bs[k + 1], y0, y1, pre)
    for k in range(L - 2, k0, -1):
        C, S, E, SE, NE = Cs[k], Ss[k], Es[k], SEs[k], NEs[k]
        _up(C, S, E, SE, NE, cps[k], invs[k], fs[k], pws[k], pes[k], bs[k], xs[k], xs[k + 1], y0, y1, pre)
    _up(Cs[k0], Ss[k0], Es[k0], SEs[k0], NEs[k0], cps[k0], invs[k0], fs[k0], pws[k0], pes[k0], b0, x0, xs[k0 + 1],
        y0, y1, pre)


@njit(cache=True)
def _down(C, S, E, SE, NE, cp, inv, f, pw, pe, b, x, bc, y0, y1, pre):
    """From a zero guess: the pre-smoothing sweep (if pre), then the restricted residual
    into bc."""
    if not pre:  # x = 0: nothing to sweep; the sweep after the correction never reads x unset
        _restrict(b, pw, pe, bc)
        return
    relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, False, y0, y1, True)
    _restrict_after_sweep(E, SE, NE, x, pw, pe, bc)


@njit(cache=True)
def _up(C, S, E, SE, NE, cp, inv, f, pw, pe, b, x, xc, y0, y1, pre):
    """The prolonged coarse correction, then the smoothing sweep: backward after a forward
    pre-sweep (pre: the adjoint, for a symmetric cycle), forward otherwise (measured on
    twin frames: fewer iterations than backward, and no interpolation pass)."""
    if pre:
        relax_strips_corrected(C, S, E, SE, NE, cp, inv, f, b, x, xc, pw, pe, True, y0, y1)
    else:
        relax_strips_wave(C, S, E, SE, NE, cp, inv, f, b, x, xc, False, y0, y1)


@njit(cache=True)
def _k_combine(C, S, E, SE, NE, b, c, v, rt):
    """First half of a two-step K-cycle: v = A c, rt = b − (c·b / c·v) v; returns
    (c·v, c·b). (The products are taken in the operator's pass.)"""
    rho1, a1, _ = _apply(C, S, E, SE, NE, c, v, True, b)
    m, n = b.shape
    t = a1 / rho1
    for i in range(m):
        for j in range(n):
            rt[i, j] = b[i, j] - t * v[i, j]
    return rho1, a1


@njit(cache=True)
def _k_combination(c, d, rho1, a1, beta, gam, a2, x):
    """x = t1·c + t2·d minimising the A-norm error over span{c, d}, from rho1 = c·Ac,
    a1 = c·b, beta = d·Ad, gam = d·Ac, a2 = d·rt (rt = b − (a1/rho1)·Ac)."""
    m, n = c.shape
    rho2 = beta - gam * gam / rho1
    if rho2 <= 1e-14 * beta:  # d adds nothing new: one step
        t1, t2 = a1 / rho1, 0.0
    else:
        t1, t2 = a1 / rho1 - gam * a2 / (rho1 * rho2), a2 / rho2
    for i in range(m):
        for j in range(n):
            x[i, j] = t1 * c[i, j] + t2 * d[i, j]


@njit(cache=True)
def _k_finish(C, S, E, SE, NE, c, v, d, w, rt, rho1, a1, x):
    """Second half: x = the A-norm-optimal combination of c and d (two flexible CG steps)."""
    beta, gam, a2 = _apply(C, S, E, SE, NE, d, w, True, v, rt)
    _k_combination(c, d, rho1, a1, beta, gam, a2, x)


@njit(cache=True, fastmath={"reassoc", "contract"}, inline="always")
def _swept_column(E, SE, NE, x, xc, rho, c, n):
    """rho[c] = the residual b − A x that the forward strip sweep after the coarse
    correction xc left on odd column c (see _restrict_after_sweep): its strip was solved
    with column c + 1 (a coarse point) at xc, so it is the coupling to that column's
    change since. Returns rho[c]·x[c]."""
    Ec = E[c]
    SEc = SE[c]
    NEc = NE[c]
    xr = x[c + 1]
    cr = xc[(c + 1) // 2]
    out = rho[c]
    xo = x[c]
    if n == 1:
        out[0] = Ec[0] * (xr[0] - cr[0])
        return out[0] * xo[0]
    out[0] = Ec[0] * (xr[0] - cr[0]) + SEc[0] * (xr[1] - cr[1])
    out[n - 1] = Ec[n - 1] * (xr[n - 1] - cr[n - 1]) + NEc[n - 1] * (xr[n - 2] - cr[n - 2])
    for r in range(1, n - 1):
        out[r] = Ec[r] * (xr[r] - cr[r]) + SEc[r] * (xr[r + 1] - cr[r + 1]) + NEc[r] * (xr[r - 1] - cr[r - 1])
    s = 0.0
    for r in range(n):
        s += out[r] * xo[r]
    return s


@njit(cache=True, fastmath={"reassoc", "contract"})  # the dots are reductions: reassoc lets them vectorise
def _k_combine_swept(E, SE, NE, b, c, xc, rho, rt):
    """_k_combine for c the output of a V(0,1) cycle whose last operation was the forward
    strip sweep after the coarse correction xc: A c = b − ρ, with the residual ρ taken
    from the sweep's bookkeeping (_swept_column, on odd columns only) instead of the
    9-point operator. rho: (m, n) scratch, rows of odd columns written (= v of
    _k_combine: A c = b − rho there, b on even columns)."""
    m, n = b.shape
    cb = 0.0
    crho = 0.0
    for col in range(m):
        bc = b[col]
        cc = c[col]
        for r in range(n):
            cb += cc[r] * bc[r]
        if col % 2 == 1 and col + 1 < m:
            crho += _swept_column(E, SE, NE, c, xc, rho, col, n)
    rho1 = cb - crho
    t = cb / rho1
    for col in range(m):
        bc = b[col]
        out = rt[col]
        if col % 2 == 1 and col + 1 < m:
            rc = rho[col]
            for r in range(n):
                out[r] = (1.0 - t) * bc[r] + t * rc[r]
        else:
            for r in range(n):
                out[r] = (1.0 - t) * bc[r]
    return rho1, cb


@njit(cache=True, fastmath={"reassoc", "contract"})
def _k_finish_swept(E, SE, NE, b, c, d, xc, rho_c, rho_d, rt, rho1, a1, x):
    """_k_finish with A d = rt − ρ_d and A c = b − ρ_c from the sweeps' bookkeeping (as
    _k_combine_swept; d the cycle of rt, its last coarse correction xc)."""
    m, n = b.shape
    a2, db = _dots(d, rt, b)
    drc = 0.0
    drd = 0.0
    for col in range(1, m - 1, 2):
        drd += _swept_column(E, SE, NE, d, xc, rho_d, col, n)
        dc = d[col]
        rc = rho_c[col]
        for r in range(n):
            drc += dc[r] * rc[r]
    _k_combination(c, d, rho1, a1, a2 - drd, db - drc, a2, x)


@njit(cache=True)
def _k_first(C, S, E, SE, NE, b, c, xc, v, rt, swept):
    """The K-steps' first half: A c from the last sweep's bookkeeping if swept (the cycle
    that made c ended with a forward strip sweep after the coarse correction xc), else
    from the operator."""
    if swept:
        return _k_combine_swept(E, SE, NE, b, c, xc, v, rt)
    return _k_combine(C, S, E, SE, NE, b, c, v, rt)


@njit(cache=True)
def _k_second(C, S, E, SE, NE, b, c, v, d, w, rt, xc, rho1, a1, x, swept):
    """The K-steps' second half, as _k_first (v: A c, or its bookkeeping residual)."""
    if swept:
        _k_finish_swept(E, SE, NE, b, c, d, xc, v, w, rt, rho1, a1, x)
    else:
        _k_finish(C, S, E, SE, NE, c, v, d, w, rt, rho1, a1, x)


@njit(cache=True)
def _k_level1(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c2, v2, d2, w2, rt2, b, x, y0, y1, pre):
    """The cycle from level 1 with two flexible CG steps on level 2 (b, x: level-1 vectors)."""
    _down(Cs[1], Ss[1], Es[1], SEs[1], NEs[1], cps[1], invs[1], fs[1], pws[1], pes[1], b, x, bs[2], y0, y1, pre)
    _v_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, 2, bs[2], c2, y0, y1, pre)
    rho1, a1 = _k_first(Cs[2], Ss[2], Es[2], SEs[2], NEs[2], bs[2], c2, xs[3], v2, rt2, not pre)
    _v_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, 2, rt2, d2, y0, y1, pre)
    _k_second(Cs[2], Ss[2], Es[2], SEs[2], NEs[2], bs[2], c2, v2, d2, w2, rt2, xs[3], rho1, a1, xs[2], not pre)
    _up(Cs[1], Ss[1], Es[1], SEs[1], NEs[1], cps[1], invs[1], fs[1], pws[1], pes[1], b, x, xs[2], y0, y1, pre)


@njit(cache=True)
def k12_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1, c2, v2, d2, w2, rt2,
              b0, x0, y0, y1, pre):
    """Hierarchy.k_cycle_into with K_LEVELS = (1, 2) in one compiled call, the same
    operations in the same order (the Python recursion and its list lookups cost ~0.5 ms
    a cycle, measured). c1 … rt1, c2 … rt2: the K-cycle's vectors on levels 1 and 2;
    needs at least four levels."""
    _down(Cs[0], Ss[0], Es[0], SEs[0], NEs[0], cps[0], invs[0], fs[0], pws[0], pes[0], b0, x0, bs[1], y0, y1, pre)
    _k_level1(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c2, v2, d2, w2, rt2, bs[1], c1, y0, y1, pre)
    rho1, a1 = _k_first(Cs[1], Ss[1], Es[1], SEs[1], NEs[1], bs[1], c1, xs[2], v1, rt1, not pre)
    _k_level1(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c2, v2, d2, w2, rt2, rt1, d1, y0, y1, pre)
    _k_second(Cs[1], Ss[1], Es[1], SEs[1], NEs[1], bs[1], c1, v1, d1, w1, rt1, xs[2], rho1, a1, xs[1], not pre)
    _up(Cs[0], Ss[0], Es[0], SEs[0], NEs[0], cps[0], invs[0], fs[0], pws[0], pes[0], b0, x0, xs[1], y0, y1, pre)


@njit(cache=True, fastmath={"reassoc"})  # a reduction: reassoc lets it vectorise
def _dots(z, u, v):
    """(z·u, z·v) in one pass."""
    a = 0.0
    b = 0.0
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            a += z[i, j] * u[i, j]
            b += z[i, j] * v[i, j]
    return a, b


# --- clusters: the near-null modes the hierarchy cannot see ------------------------------
#
# (numba passes every array argument of a call with a reference count: in loops over
# nodes, small helpers taking arrays cost ~100 ns a call, measured. The stencil rows below
# are therefore written out in place, and the union is inlined by numba (_unite: the same
# time as written out, measured).)

@njit(cache=True)
def _label_sets(par, length, size, lab, R, max_size):
    """Labels of the sets of runs 0 … R−1: lab[k] = 0, 1, … (in root order) for the sets
    of 2 … max_size nodes, −1 otherwise (length: nodes per run; size: scratch). Returns
    the number of labels."""
    for k in range(R):  # compress: a set's root is its smallest run, met first
        par[k] = par[par[k]]
        size[k] = 0
    for k in range(R):
        size[par[k]] += length[k]
    nk = 0
    for k in range(R):
        root = par[k]
        keep = root == k and 2 <= size[k] <= max_size
        lab[k] = nk if keep else -1
        nk += keep
        lab[k] = lab[root]
    return nk


@njit(cache=True, inline="always")  # inlined into the loops: no call, no reference counts
def _unite(par, x, y):
    """Union of the sets of x and y (roots: the smaller index): Rem's algorithm with
    splicing (Patwary, Blair & Manne, SEA 2010); most pairs here already share a set and
    stop at the first test."""
    while par[x] != par[y]:
        if par[x] < par[y]:  # x: the one whose parent is the larger
            x, y = y, x
        if x == par[x]:
            par[x] = par[y]
            return
        z = par[x]
        par[x] = par[y]  # splice: x's parent drops to y's
        x = z


@njit(cache=True)
def cluster_setup(C, S, E, SE, NE, t0, t1, max_size, run, start, ibuf, par0, par1, length, size, lab_run, lab0, lab1,
                  invd0, invd1, g0, parent0, first, rows, m0, m1):
    """The clusters: level 0 the connected sets of edges with weight ≥ t0, level 1 those of
    weight ≥ t1 (t1 < t0, so each level-1 cluster is a union of level-0 ones and single
    nodes), each kept if it has 2 … max_size nodes. lab0, lab1 (m·n, node c·n + r): the
    node's cluster or −1; invd: 1 / (1_kᵀ A 1_k); g0[k] = 1_Kᵀ A 1_k and parent0[k] = K
    for the level-1 cluster K holding level-0 cluster k (−1: none kept); these four have
    room for one more entry, written by the nodes of no cluster; first, rows, m0, m1: the
    clusters' nodes (cluster_members), listed before the diagonals so that these visit
    only them. Returns (n0, n1). The rest: int32 scratch of m·n (run, start, par0, par1,
    length, size, lab_run) and 6·n (ibuf). (A helper called per node would cost ~100 ns
    in reference counts, measured: the loops are written out, the union inlined.)

    Union-find on the vertical runs of links ≥ t0 (run[i]: node i's run), so that an
    edge costs a union only where it joins a new pair of runs: the consecutive edges
    between two columns mostly join the same pair. The weights are speckle, so branches
    on them mispredict half the time (measured: ~5 ns a node): the runs and the list of
    new pairs are formed without branches (the new-pair flags in a vectorised pass: t0,
    t1 in the weights' dtype, or the comparisons convert), the unions only are branched
    on. The unions are Rem's with splicing (_unite): most pairs are already in one set
    and stop at the first test. Measured on twin frames, against path halving and a flag
    loop with carried state: the union phase 3.4–3.6 → 2.45 ms."""
    m, n = C.shape
    N = m * n
    R = 0
    flag = ibuf[2 * n:3 * n]
    for c in range(m):  # the runs; length[k]: run k's first node, for now
        base = c * n
        Sc = S[c]
        for r in range(n):
            s = np.int32(r == 0) | np.int32(Sc[r - 1 if r > 0 else 0] < t0)
            start[base + r] = s
            length[R] = base + r
            R += s
            run[base + r] = R - 1
    for k in range(R):
        length[k] = (length[k + 1] if k + 1 < R else N) - length[k]
        par0[k] = k
        par1[k] = k
    for c in range(m):
        base = c * n
        Sc = S[c]
        q = 0  # level-1 links between the runs of this column: [t1, t0)
        for r in range(1, n):
            ibuf[q] = run[base + r]
            q += start[base + r] & np.int32(Sc[r - 1] >= t1)
        for k in range(q):
            x = ibuf[k] - 1
            y = ibuf[k]
            _unite(par1, x, y)
        if c == 0:
            continue
        prev = base - n
        sp = start[prev:base]
        sc = start[base:base + n]
        rp = run[prev:base]
        rc = run[base:base + n]
        for d in range(3):  # the edges from column c − 1: right, down-right, up-right
            Wc = E[c - 1] if d == 0 else SE[c - 1] if d == 1 else NE[c - 1]
            dr = 0 if d == 0 else 1 if d == 1 else -1
            lo = 1 if dr < 0 else 0
            hi = n - 1 if dr > 0 else n
            # a new pair: a strong edge after a weak one, or a run starting in either
            # column; bit 0: level 0, bit 1: level 1 (bitwise, not `and` / `or`: those
            # short-circuit, i.e. branch; a pass with no carried state: it vectorises)
            w = Wc[lo]
            flag[lo] = np.int32(w >= t0) | (np.int32(w >= t1) << 1)
            for r in range(lo + 1, hi):
                w = Wc[r]
                wp = Wc[r - 1]
                fresh = sp[r] | sc[r + dr]
                flag[r] = ((np.int32(w >= t0) & (fresh | np.int32(wp < t0)))
                           | ((np.int32(w >= t1) & (fresh | np.int32(wp < t1))) << 1))
            q0 = 0
            q1 = 0
            for r in range(lo, hi):
                fl = flag[r]
                ibuf[q0] = r
                q0 += fl & 1
                ibuf[n + q1] = r
                q1 += fl >> 1
            for level in range(2):
                par = par0 if level == 0 else par1
                for k in range(q0 if level == 0 else q1):
                    r = ibuf[level * n + k]
                    x = rp[r]
                    y = rc[r + dr]
                    _unite(par, x, y)
    n0 = _label_sets(par0, length, size, lab_run, R, max_size)
    lab_run1 = par0  # the level-0 parents are no longer needed: their room takes level 1's labels
    n1 = _label_sets(par1, length, size, lab_run1, R, max_size)
    cluster_members(run, lab_run, lab_run1, m, n, lab0, lab1, first, rows, m0, m1)  # then no branch on the speckle per node
    # 1_kᵀ A 1_k = Σ_{i∈k} (C_i − Σ_{j∈k} w_ij), and g0[k] = 1_Kᵀ A 1_k = Σ_{i∈k} (C_i −
    # Σ_{j∈K} w_ij): per node, then summed (entry −1 = the last: the nodes of no cluster)
    invd0[: n0 + 1] = 0.0
    invd1[: n1 + 1] = 0.0
    g0[: n0 + 1] = 0.0
    invd0[-1] = 0.0
    for c in range(m):
        for k in range(first[c], first[c + 1]):
            r = rows[k]
            i = c * n + r
            a0 = m0[k]
            a1 = m1[k]
            v0 = C[c, r]  # minus the links to the same cluster, level 0 and 1
            v1 = C[c, r]
            if 0 < c < m - 1 and 0 < r < n - 1:  # interior: branch-free (lab == a as 0 / 1)
                for q in range(8):
                    if q == 0:
                        j, w = i - 1, S[c, r - 1]
                    elif q == 1:
                        j, w = i + 1, S[c, r]
                    elif q == 2:
                        j, w = i - n, E[c - 1, r]
                    elif q == 3:
                        j, w = i - n - 1, SE[c - 1, r - 1]
                    elif q == 4:
                        j, w = i - n + 1, NE[c - 1, r + 1]
                    elif q == 5:
                        j, w = i + n, E[c, r]
                    elif q == 6:
                        j, w = i + n + 1, SE[c, r]
                    else:
                        j, w = i + n - 1, NE[c, r]
                    v0 -= w * (lab0[j] == a0)
                    v1 -= w * (lab1[j] == a1)
            else:
                for q in range(8):
                    if q == 0:
                        if r == 0:
                            continue
                        j, w = i - 1, S[c, r - 1]
                    elif q == 1:
                        if r == n - 1:
                            continue
                        j, w = i + 1, S[c, r]
                    elif q < 5:
                        if c == 0:
                            continue
                        if q == 2:
                            j, w = i - n, E[c - 1, r]
                        elif q == 3:
                            if r == 0:
                                continue
                            j, w = i - n - 1, SE[c - 1, r - 1]
                        else:
                            if r == n - 1:
                                continue
                            j, w = i - n + 1, NE[c - 1, r + 1]
                    else:
                        if c == m - 1:
                            continue
                        if q == 5:
                            j, w = i + n, E[c, r]
                        elif q == 6:
                            if r == n - 1:
                                continue
                            j, w = i + n + 1, SE[c, r]
                        else:
                            if r == 0:
                                continue
                            j, w = i + n - 1, NE[c, r]
                    v0 -= w * (lab0[j] == a0)
                    v1 -= w * (lab1[j] == a1)
            invd0[a0] += v0  # entry −1: the nodes of no cluster
            g0[a0] += v1 * (a1 >= 0)
            parent0[a0] = a1
            invd1[a1] += v1
    for k in range(n0):
        invd0[k] = 1.0 / invd0[k]
    for k in range(n1):
        invd1[k] = 1.0 / invd1[k]
    return n0, n1


@njit(cache=True)
def cluster_members(run, lab_run0, lab_run1, m, n, lab0, lab1, first, rows, m0, m1):
    """Each node's cluster at both levels (lab0, lab1, from its run's), and the nodes in a
    cluster at either level, column by column: column c's are rows[first[c]:first[c+1]],
    with their labels m0, m1 (−1: none at that level), so that the corrections visit only
    them. One pass. Returns their number."""
    k = 0
    for c in range(m):
        first[c] = k
        base = c * n
        for r in range(n):
            q = run[base + r]
            a0 = lab_run0[q]
            a1 = lab_run1[q]
            lab0[base + r] = a0
            lab1[base + r] = a1
            rows[k] = r
            m0[k] = a0
            m1[k] = a1
            k += (a0 >= 0) | (a1 >= 0)  # branch-free: the labels are speckle
    first[m] = k
    return k


@njit(cache=True, fastmath={"reassoc"})  # the products are reductions: reassoc lets them vectorise
def cluster_correct(E, SE, NE, z, xc, first, rows, m0, m1, invd0, invd1, g0, parent0, n0, n1, rho0, rho1, u, v):
    """z += the cluster corrections, for z the output of a cycle whose last operation was
    the forward strip sweep after the coarse correction xc (level 1's solution); returns
    (z·u, z·v) of the corrected z (for the outer iteration). The clusters' nodes are
    listed by cluster_members.

    Each cluster's constant is shifted by the energy-optimal amount 1_kᵀ ρ / 1_kᵀ A 1_k
    (ρ = r − A z): all level-0 clusters at once, then the level-1 clusters against the
    residual left by their level-0 ones (g0; the couplings to other level-0 clusters,
    < t1, are left out). ρ is not formed with the operator: after that sweep it is zero
    on every strip's first column and, on its second column c, is the coupling to column
    c + 1's change between the value the strip was solved against (P xc = xc at a coarse
    point) and its final value (as in _restrict_after_sweep)."""
    m, n = z.shape
    rho0[:n0] = 0.0
    rho1[:n1] = 0.0
    for c in range(1, m - 1, 2):
        J = (c + 1) // 2
        zr = z[c + 1]
        xr = xc[J]
        Ec = E[c]
        SEc = SE[c]
        NEc = NE[c]
        for k in range(first[c], first[c + 1]):
            r = rows[k]
            res = Ec[r] * (zr[r] - xr[r])
            if r < n - 1:
                res += SEc[r] * (zr[r + 1] - xr[r + 1])
            if r > 0:
                res += NEc[r] * (zr[r - 1] - xr[r - 1])
            rho0[m0[k]] += res  # entry −1 (no cluster) collects the rest and is reset below
            rho1[m1[k]] += res
    for k in range(n0):
        rho0[k] *= invd0[k]  # now the level-0 shifts
        K = parent0[k]
        if K >= 0:
            rho1[K] -= g0[k] * rho0[k]
    for k in range(n1):
        rho1[k] *= invd1[k]
    rho0[-1] = 0.0  # the entry of the nodes of no cluster (label −1)
    rho1[-1] = 0.0
    for c in range(m):
        zc = z[c]
        for k in range(first[c], first[c + 1]):
            zc[rows[k]] += rho0[m0[k]] + rho1[m1[k]]
    return _dots(z, u, v)


# --- the outer iteration: flexible CG, compiled whole -------------------------------------

@njit(cache=True, fastmath={"reassoc"})  # a reduction: reassoc lets it vectorise
def _dot(a, b):
    s = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            s += a[i, j] * b[i, j]
    return s


@njit(cache=True, fastmath={"reassoc"})  # a reduction: reassoc lets it vectorise
def _cg_start(b, x, r):
    """x = 0, r = b (in r's dtype); returns b·b (one pass)."""
    s = 0.0
    for i in range(b.shape[0]):
        for j in range(b.shape[1]):
            v = b[i, j]
            x[i, j] = 0.0
            r[i, j] = v
            s += v * v
    return s


@njit(cache=True, fastmath={"reassoc"})  # a reduction: reassoc lets it vectorise
def _cg_update(step, p, Ap, x, r):
    """x += step·p, r −= step·Ap; returns r·r (one pass)."""
    s = 0.0
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            x[i, j] += step * p[i, j]
            v = r[i, j] - step * Ap[i, j]
            r[i, j] = v
            s += v * v
    return s


@njit(cache=True)
def _xpay(x, beta, p):
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            p[i, j] = x[i, j] + beta * p[i, j]


@njit(cache=True)
def _precondition(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1, c2, v2, d2, w2, rt2,
                  r, z, y0, y1, pre, clusters, cl_idx, cl_val, n0, n1, u, v):
    """z = the K-cycle of r (k12_cycle; on fewer than four levels, a V-cycle; pre: of
    V(1,1) cycles), then the cluster corrections (if clusters: cluster_correct, which
    needs V(0,1) cycles); returns (z·u, z·v)."""
    nl = len(Cs)
    if nl >= 4:
        k12_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1, c2, v2, d2, w2, rt2,
                  r, z, y0, y1, pre)
    else:
        _v_cycle(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, 0, r, z, y0, y1, pre)
    if pre or nl < 2:
        return _dots(z, u, v)
    return _correct(Es[0], SEs[0], NEs[0], z, xs[1], clusters, cl_idx, cl_val, n0, n1, u, v)


@njit(cache=True)
def _correct(E, SE, NE, z, xc, clusters, cl_idx, cl_val, n0, n1, u, v):
    """cluster_correct if clusters (cl_idx, cl_val: the clusters' arrays, Workspace.clusters),
    else only the products; returns (z·u, z·v)."""
    if not clusters:
        return _dots(z, u, v)
    first, rows, m0, m1, parent0 = cl_idx
    invd0, invd1, g0, rho0, rho1 = cl_val
    return cluster_correct(E, SE, NE, z, xc, first, rows, m0, m1, invd0, invd1, g0, parent0, n0, n1, rho0, rho1, u, v)


@njit(cache=True)
def fcg(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1, c2, v2, d2, w2, rt2,
        G, b, r, z, p, Ap, x, y0, y1, pre, clusters, cl_idx, cl_val, n0, n1, warm, tol, max_iterations):
    """Flexible (Polak–Ribière) CG on the fine operator in Laplacian form (apply_fine: the
    finest stencil Ss[0] … NEs[0] and the seed weights G), preconditioned by _precondition,
    from x = 0 or (warm) from the x given, until ‖r‖ ≤ tol·‖b‖. Returns the iteration
    count, −1 if not converged in max_iterations. One compiled call per solve: the loop's
    dozens of calls from Python and their argument tuples had cost ~1 ms a frame
    (interpreter, dispatch, garbage collection; measured by sampling)."""
    cast = np.empty(1, x.dtype)  # the updates' coefficients in the vectors' dtype: no conversions in their passes
    S, E, SE, NE = Ss[0], Es[0], SEs[0], NEs[0]
    if warm:  # the cycle has no pre-smoothing: take the start's rough error off first
        bb = _dot(b, b)
        relax_strips(Cs[0], S, E, SE, NE, cps[0], invs[0], fs[0], b, x, False, y0, y1)
        residual_fine(S, E, SE, NE, G, b, x, r)
        rr = _dot(r, r)
    else:
        bb = _cg_start(b, x, r)
        rr = bb
    stop = tol * tol * bb
    if rr <= stop:
        return 0
    rz = _precondition(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1,
                       c2, v2, d2, w2, rt2, r, z, y0, y1, pre, clusters, cl_idx, cl_val, n0, n1, r, r)[0]
    p[:] = z
    iterations = 0
    while True:
        step = rz / apply_fine(S, E, SE, NE, G, p, Ap)
        cast[0] = step
        rr = _cg_update(cast[0], p, Ap, x, r)
        iterations += 1
        if rr <= stop:
            return iterations
        if iterations >= max_iterations:
            return -1
        rz_new, z_ap = _precondition(Cs, Ss, Es, SEs, NEs, cps, invs, fs, pws, pes, bs, xs, c1, v1, d1, w1, rt1,
                                     c2, v2, d2, w2, rt2, r, z, y0, y1, pre, clusters, cl_idx, cl_val, n0, n1, r, Ap)
        # β = z·(r_new − r_old)/rz_old, r_old − r_new = step·Ap
        cast[0] = -step * z_ap / rz
        _xpay(z, cast[0], p)  # p = z + β p
        rz = rz_new


class _Arena:
    """Arrays carved from large buffers (a new one when the current is full). numpy asks
    the kernel for transparent huge pages on buffers of 4 MiB and more (madvise), so a
    workspace's ~50 MB sit on 2 MiB pages instead of ~12,000 small ones, whose TLB misses
    the cycles' many streams otherwise pay (measured: Workspace)."""

    def __init__(self, chunk: int):
        self.chunk = int(chunk)  # bytes per buffer
        self._buf = None
        self._used = 0

    def take(self, shape, dtype, zero: bool = False) -> np.ndarray:
        dtype = np.dtype(dtype)
        size = int(np.prod(shape)) * dtype.itemsize
        if self._buf is None or self._used + size > self._buf.size:
            self._buf = np.empty(max(self.chunk, size), np.uint8)
            self._used = 0
        a = self._buf[self._used:self._used + size].view(dtype).reshape(shape)
        self._used += -(-size // 64) * 64  # the next array on a cache line of its own
        if zero:
            a[...] = 0
        return a


class Workspace:
    """Every level's arrays for one fine-grid shape (m columns × n rows), allocated once:
    fresh large arrays cost page faults on every frame (measured: several ms per frame).
    All of them come from an arena of huge pages (_Arena: 0.97–0.99× per frame,
    measured alternating)."""

    def __init__(self, m: int, n: int, dtype=np.float64):
        self.shape = (m, n)
        self.dtype = np.dtype(dtype)
        # one buffer for all (~250 bytes per fine node with a float32 hierarchy, 51 MB at
        # 550×375); small workspaces stay under numpy's 4 MiB huge-page threshold
        self._arena = arena = _Arena(260 * m * n * max(self.dtype.itemsize, 4) // 4)
        sizes = [m]
        while sizes[-1] > 1:
            sizes.append((sizes[-1] + 1) // 2)
        lists = {k: List() for k in ("C", "S", "E", "SE", "NE", "cp", "inv", "f", "pw", "pe", "b", "x")}
        for mk in sizes:
            for k in ("C", "S", "E", "SE", "NE", "pw", "pe", "b", "x"):
                lists[k].append(arena.take((mk, n), dtype, zero=True))
            lists["cp"].append(arena.take(n, dtype, zero=True))
            lists["inv"].append(arena.take(n, dtype, zero=True))
            lists["f"].append(arena.take((max(mk // 2, 1), n, STRIP_RECORD), dtype, zero=True))
        self.lists = lists
        # the seed weights of the first and last rows: with them the outer iteration applies
        # the finest level's stencil (in the hierarchy's dtype) in Laplacian form, apply_fine
        self.ground = arena.take((m, 2), np.float64, zero=True)
        self.y0, self.y1 = arena.take(2 * n, dtype), arena.take(2 * n, dtype)  # two strips' vectors (relax_strips_wave)
        # edge weights and the weighted image (image_stencil); float32: numpy's exp is twice
        # as fast there, and a weight's relative rounding (6e-8) is far below the map's accuracy
        self.scratch = arena.take((5, m, n + 2), np.float32)
        self._kscratch = {}  # level: the K-cycle's five vectors there (allocated on first use)
        self.rhs = arena.take((m, n), np.float64)
        self._outer = {}  # dtype: the outer iteration's vectors (allocated on first use)
        N = m * n
        self.run, self.start, self.par0, self.par1, self.length, self.size, self.lab_run, self.lab0, self.lab1 = (
            arena.take(N, np.int32) for _ in range(9))
        self.ibuf = arena.take(6 * n, np.int32)
        self.invd0, self.invd1, self.g0 = (arena.take(N // 2 + 2, np.float64) for _ in range(3))
        self.parent0 = arena.take(N // 2 + 2, np.int32)
        self.rho0, self.rho1 = arena.take(N // 2 + 2, np.float64), arena.take(N // 2 + 2, np.float64)
        self.n_clusters = (0, 0)
        self.first = arena.take(m + 1, np.int32)  # the clusters' nodes (cluster_members)
        self.rows, self.m0, self.m1 = (arena.take(N, np.int32) for _ in range(3))

    def outer(self, dtype) -> tuple:
        """The outer iteration's vectors r, z, p, Ap and the iterate x, in `dtype`."""
        dtype = np.dtype(dtype)
        if dtype not in self._outer:
            self._outer[dtype] = tuple(self._arena.take(self.shape, dtype) for _ in range(5))
        return self._outer[dtype]

    def clusters(self) -> tuple:
        """The clusters' arrays as cluster_correct reads them: (first, rows, m0, m1, parent0)
        and (invd0, invd1, g0, rho0, rho1)."""
        return (self.first, self.rows, self.m0, self.m1, self.parent0), (self.invd0, self.invd1, self.g0, self.rho0,
                                                                           self.rho1)

    def kscratch(self, k: int) -> tuple:
        if k not in self._kscratch:
            self._kscratch[k] = tuple(self._arena.take(self.lists["C"][k].shape, self.dtype) for _ in range(5))
        return self._kscratch[k]

    def fine(self):
        """The finest level's stencil arrays (C, S, E, SE, NE; the hierarchy's dtype) and
        the right-hand side (float64)."""
        return (*(self.lists[k][0] for k in ("C", "S", "E", "SE", "NE")), self.rhs)


class Hierarchy:
    """Every level's stencil, smoother factors and interpolation weights for one frame.

    With a Workspace whose finest stencil arrays are C … NE themselves, nothing is
    allocated or copied (the fast path); otherwise the fine stencil is copied in."""

    def __init__(self, C, S, E, SE, NE, workspace: Workspace | None = None, clusters: bool = True):
        ws = workspace if workspace is not None else Workspace(*C.shape)
        L = ws.lists
        for key, arr in zip(("C", "S", "E", "SE", "NE"), (C, S, E, SE, NE)):
            if L[key][0] is not arr:
                L[key][0][:] = arr
        _setup(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"])
        self.ws = ws
        self.levels = [tuple(L[k][i] for k in ("C", "S", "E", "SE", "NE")) for i in range(len(L["C"]))]
        self.clusters = bool(clusters)
        if clusters:
            self.setup_clusters()

    def setup_clusters(self, max_size: int = CLUSTER_MAX_SIZE) -> tuple[int, int]:
        """The clusters of the finest level (cluster_setup) and their node lists."""
        ws = self.ws
        t0, t1 = (self.levels[0][0].dtype.type(t) for t in CLUSTER_THRESHOLDS)  # compared in the weights' dtype
        ws.n_clusters = cluster_setup(*self.levels[0], t0, t1, max_size,
                                      ws.run, ws.start, ws.ibuf, ws.par0, ws.par1, ws.length, ws.size, ws.lab_run,
                                      ws.lab0, ws.lab1, ws.invd0, ws.invd1, ws.g0, ws.parent0, ws.first, ws.rows,
                                      ws.m0, ws.m1)
        return ws.n_clusters

    def v_cycle_into(self, b: np.ndarray, x: np.ndarray) -> None:
        """x = V-cycle(b): one symmetric V(1,1)-cycle from a zero guess, an SPD
        approximation of A⁻¹ b. x, b: C-contiguous (m, n) float64; b is not changed."""
        L = self.ws.lists
        _v_cycle(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"],
                 L["b"], L["x"], 0, b, x, self.ws.y0, self.ws.y1, True)

    def correct_clusters(self, z: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[float, float]:
        """z += the cluster corrections (cluster_correct), for z just computed by
        k_cycle_into with pre=False; returns (z·u, z·v) (taken in the same pass)."""
        if len(self.levels) < 2:
            return _dots(z, u, v)
        ws, L = self.ws, self.ws.lists
        return _correct(L["E"][0], L["SE"][0], L["NE"][0], z, L["x"][1], self.clusters, *ws.clusters(), *ws.n_clusters,
                        u, v)

    def solve(self, b: np.ndarray, r: np.ndarray, z: np.ndarray, p: np.ndarray, Ap: np.ndarray, x: np.ndarray,
              tol: float, warm: bool = False, max_iterations: int = 200, pre: bool = False) -> int:
        """x ≈ A⁻¹ b for the finest level (A in Laplacian form: apply_fine) by flexible CG
        preconditioned by the K-cycle and the cluster corrections (fcg, one compiled call),
        from x = 0 or (warm) the x given; r, z, p, Ap: scratch of x's shape and dtype.
        pre: V(1,1) cycles (tight tolerances), without the cluster corrections, which
        read the residual of a cycle ending in the forward sweep (V(0,1)). Returns the
        iteration count, −1 if ‖b − A x‖ ≤ tol·‖b‖ was not reached in max_iterations."""
        shape = self.ws.shape
        if b.shape != shape or b.dtype != np.float64 or not b.flags.c_contiguous:
            raise ValueError(f"b must be a C-contiguous float64 array of the fine shape {shape}, got {b.dtype} {b.shape}")
        for name, v in zip(("r", "z", "p", "Ap", "x"), (r, z, p, Ap, x)):
            if v.shape != shape or v.dtype != x.dtype or v.dtype not in (np.float32, np.float64) \
                    or not v.flags.c_contiguous:
                raise ValueError(f"{name} must be C-contiguous, of the fine shape {shape} and x's dtype "
                                 f"(float32 or float64), got {v.dtype} {v.shape}")
        if not (tol > 0.0 and np.isfinite(tol)):
            raise ValueError(f"tol must be a finite number > 0, got {tol}")
        if max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
        ws, L = self.ws, self.ws.lists
        nl = len(self.levels)
        k1 = ws.kscratch(1) if nl >= 4 else (L["x"][0],) * 5  # (unused below four levels)
        k2 = ws.kscratch(2) if nl >= 4 else (L["x"][0],) * 5
        n0, n1 = ws.n_clusters
        return fcg(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"], L["b"],
                   L["x"], *k1, *k2, ws.ground, b, r, z, p, Ap, x, ws.y0, ws.y1, pre, self.clusters,
                   *ws.clusters(), n0, n1, warm, tol, max_iterations)

    def v_cycle(self, b: np.ndarray) -> np.ndarray:
        x = np.empty_like(b)
        self.v_cycle_into(np.ascontiguousarray(b, dtype=np.float64), x)
        return x

    def k_cycle_into(self, b: np.ndarray, x: np.ndarray, k_levels: tuple = K_LEVELS, pre: bool = False) -> None:
        """x ≈ A⁻¹ b by a K-cycle of V(0,1) cycles: on every level only the forward strip
        sweep after the coarse correction (no pre-smoothing), and on the levels k_levels
        (≥ 1) the problem is solved by two flexible-CG steps preconditioned by the cycle
        from that level down (Notay & Vassilevski, Numer. Linear Algebra Appl. 15, 2008).
        Neither symmetric nor linear in b: use it inside flexible CG. pre: V(1,1) cycles
        instead (symmetric smoothing; slower to the map's accuracy but with a better
        asymptotic rate, for tight tolerances)."""
        nl = len(self.levels)
        k_levels = tuple(k for k in k_levels if 1 <= k <= nl - 2)
        if k_levels == (1, 2) and nl >= 4:  # the fast path's cycle, compiled whole
            L, ws = self.ws.lists, self.ws
            k12_cycle(L["C"], L["S"], L["E"], L["SE"], L["NE"], L["cp"], L["inv"], L["f"], L["pw"], L["pe"],
                      L["b"], L["x"], *ws.kscratch(1), *ws.kscratch(2), b, x, ws.y0, ws.y1, pre)
            return
        self._cycle(0, b, x, k_levels, pre)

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
            swept = not pre and k + 2 < len(self.levels)  # level k + 1's cycle ends with a strip sweep
            xcc = L["x"][min(k + 2, len(self.levels) - 1)]  # the coarse correction of level k + 1's last sweep
            self._cycle(k + 1, bc, c, k_levels, pre)
            rho1, a1 = _k_first(*stencil, bc, c, xcc, v, rt, swept)
            self._cycle(k + 1, rt, d, k_levels, pre)
            _k_second(*stencil, bc, c, v, d, w, rt, xcc, rho1, a1, xc, swept)
        else:
            self._cycle(k + 1, bc, xc, k_levels, pre)
        _up(*lv, b, x, xc, ws.y0, ws.y1, pre)
