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
    preconditions conjugate gradients.

Arrays are stored column-major as [column, row] so each vertical chain is contiguous.
A level's stencil (symmetric, 9-point) is five arrays: C (diagonal) and the positive
couplings S (r, r+1), E (c, c+1), SE (r, c)–(r+1, c+1), NE (r, c)–(r−1, c+1).
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
def line_factor(C, S):
    """Thomas factors of every column's tridiagonal chain (diag C, off-diagonal −S)."""
    m, n = C.shape
    cp = np.empty((m, n))
    inv = np.empty((m, n))
    for c in range(m):
        inv[c, 0] = 1.0 / C[c, 0]
        cp[c, 0] = -S[c, 0] * inv[c, 0]
        for r in range(1, n):
            inv[c, r] = 1.0 / (C[c, r] + S[c, r - 1] * cp[c, r - 1])
            cp[c, r] = -S[c, r] * inv[c, r]
    return cp, inv


@njit(cache=True)
def strip_factor(C, S, E, SE, NE):
    """Block-Thomas factors of every two-column strip (c, c+1), c = 0 … m−2.

    Unknowns per row u_r = (x[c, r], x[c+1, r]); D_r = [[C_c, −E], [−E, C_c+1]],
    L_r (to u_{r−1}) = [[−S_c, −NE_c], [−SE_c, −S_c+1]] (at r−1 / r), U_r = L_{r+1}ᵀ.
    Stores Dp_r⁻¹ (symmetric: a00, a01, a11) and G_r = Dp_r⁻¹ U_r (g00 … g11)."""
    m, n = C.shape
    f = np.zeros((7, max(m - 1, 1), n))
    for c in range(m - 1):
        for r in range(n):
            d00 = C[c, r]
            d01 = -E[c, r]
            d11 = C[c + 1, r]
            if r > 0:
                l00 = -S[c, r - 1]
                l01 = -NE[c, r]
                l10 = -SE[c, r - 1]
                l11 = -S[c + 1, r - 1]
                g00, g01, g10, g11 = f[3, c, r - 1], f[4, c, r - 1], f[5, c, r - 1], f[6, c, r - 1]
                d00 -= l00 * g00 + l01 * g10
                d01 -= l00 * g01 + l01 * g11
                d11 -= l10 * g01 + l11 * g11
            inv_det = 1.0 / (d00 * d11 - d01 * d01)
            a00 = d11 * inv_det
            a01 = -d01 * inv_det
            a11 = d00 * inv_det
            f[0, c, r] = a00
            f[1, c, r] = a01
            f[2, c, r] = a11
            if r < n - 1:
                u00 = -S[c, r]
                u01 = -SE[c, r]
                u10 = -NE[c, r + 1]
                u11 = -S[c + 1, r]
                f[3, c, r] = a00 * u00 + a01 * u10
                f[4, c, r] = a00 * u01 + a01 * u11
                f[5, c, r] = a01 * u00 + a11 * u10
                f[6, c, r] = a01 * u01 + a11 * u11
    return f


@njit(cache=True)
def _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1):
    """Exact joint solve of columns c and c+1 with columns c−1 and c+2 held."""
    m, n = C.shape
    for r in range(n):
        s0 = b[c, r]
        if c > 0:
            s0 += E[c - 1, r] * x[c - 1, r]
            if r > 0:
                s0 += SE[c - 1, r - 1] * x[c - 1, r - 1]
            if r < n - 1:
                s0 += NE[c - 1, r + 1] * x[c - 1, r + 1]
        s1 = b[c + 1, r]
        if c + 2 < m:
            s1 += E[c + 1, r] * x[c + 2, r]
            if r < n - 1:
                s1 += SE[c + 1, r] * x[c + 2, r + 1]
            if r > 0:
                s1 += NE[c + 1, r] * x[c + 2, r - 1]
        if r > 0:
            # s −= L_r y_{r−1}
            s0 += S[c, r - 1] * y0[r - 1] + NE[c, r] * y1[r - 1]
            s1 += SE[c, r - 1] * y0[r - 1] + S[c + 1, r - 1] * y1[r - 1]
        y0[r] = f[0, c, r] * s0 + f[1, c, r] * s1
        y1[r] = f[1, c, r] * s0 + f[2, c, r] * s1
    x[c, n - 1] = y0[n - 1]
    x[c + 1, n - 1] = y1[n - 1]
    for r in range(n - 2, -1, -1):
        x0 = y0[r] - f[3, c, r] * x[c, r + 1] - f[4, c, r] * x[c + 1, r + 1]
        x1 = y1[r] - f[5, c, r] * x[c, r + 1] - f[6, c, r] * x[c + 1, r + 1]
        x[c, r] = x0
        x[c + 1, r] = x1


@njit(cache=True)
def _relax_column(C, S, E, SE, NE, cp, inv, b, x, c, y):
    """Exact solve of column c alone with its neighbours held."""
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
    y[0] = y[0] * inv[c, 0]
    for r in range(1, n):
        y[r] = (y[r] + S[c, r - 1] * y[r - 1]) * inv[c, r]
    x[c, n - 1] = y[n - 1]
    for r in range(n - 2, -1, -1):
        x[c, r] = y[r] - cp[c, r] * x[c, r + 1]


@njit(cache=True)
def relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, reverse, y0, y1):
    """Block Gauss–Seidel over the strips (0, 1), (2, 3), …; with an odd column count the
    last column is solved alone. `reverse` runs the blocks backwards (the adjoint sweep,
    for a symmetric V-cycle)."""
    m = C.shape[0]
    nb = (m + 1) // 2
    for k in range(nb):
        j = nb - 1 - k if reverse else k
        c = 2 * j
        if c + 1 < m:
            _relax_strip(C, S, E, SE, NE, f, b, x, c, y0, y1)
        else:
            _relax_column(C, S, E, SE, NE, cp, inv, b, x, c, y0)


@njit(cache=True)
def apply_operator(C, S, E, SE, NE, x, out):
    """out = A x for the 9-point stencil."""
    m, n = C.shape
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


@njit(cache=True)
def apply_operator_dot(C, S, E, SE, NE, x, out):
    """out = A x and returns x·out (one pass, for conjugate gradients)."""
    apply_operator(C, S, E, SE, NE, x, out)
    m, n = C.shape
    s = 0.0
    for c in range(m):
        for r in range(n):
            s += x[c, r] * out[c, r]
    return s


@njit(cache=True)
def residual(C, S, E, SE, NE, b, x, out):
    """out = b − A x."""
    apply_operator(C, S, E, SE, NE, x, out)
    m, n = C.shape
    for c in range(m):
        for r in range(n):
            out[c, r] = b[c, r] - out[c, r]


@njit(cache=True)
def interpolation_weights(C, S, E, SE, NE):
    """Odd column i takes pw·(column i−1) + pe·(column i+1), row by row.

    The weights follow Schaffer's semicoarsening (SIAM J. Sci. Comput. 20(1), 1998): solve
    the odd column's own vertical chain with its west (east) couplings as the source, so a
    node tied strongly to its column takes the weights of the whole chain segment, not the
    ratio of its own tiny horizontal links (a pointwise ratio made coarse basis functions
    rough along the column and stalled the V-cycle at a factor 0.95 on speckle). The chain
    is solved without its seed links (Neumann ends) so that pw + pe = 1 and a smooth error
    is interpolated exactly next to the seeded rows too.
    """
    m, n = C.shape
    pw = np.zeros((m, n))
    pe = np.zeros((m, n))
    cp = np.empty(n)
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
    out[dr + 1, G − c//2 + 1, r] (a small buffer, reused: the full A·P no longer fits cache)."""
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
def galerkin(C, S, E, SE, NE, pw, pe):
    """Pᵀ A P on the coarse grid of columns 0, 2, 4, … (a 9-point stencil again).

    Per coarse column J: the rows of AP of fine columns 2J−1, 2J, 2J+1 (each fine node
    against coarse columns c//2 − 1 … c//2 + 2), then Pᵀ(AP) for the five stored
    directions only. Node g's parents are column g//2 with weight W1 and, for odd columns,
    g//2 + 1 with weight W2."""
    m, n = C.shape
    mc = (m + 1) // 2
    W1 = np.ones((m, n))
    W2 = np.zeros((m, n))
    for c in range(1, m, 2):
        W1[c] = pw[c]
        if c + 1 < m:
            W2[c] = pe[c]
    prev = np.zeros((3, 4, n))  # AP row of column 2J − 1
    cur = np.zeros((3, 4, n))
    nxt = np.zeros((3, 4, n))
    Cc = np.zeros((mc, n))
    Sc = np.zeros((mc, n))
    Ec = np.zeros((mc, n))
    SEc = np.zeros((mc, n))
    NEc = np.zeros((mc, n))
    for J in range(mc):
        c = 2 * J
        _ap_column(C, S, E, SE, NE, W1, W2, c, cur)
        if c + 1 < m:
            _ap_column(C, S, E, SE, NE, W1, W2, c + 1, nxt)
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
    return Cc, Sc, Ec, SEc, NEc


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


class Hierarchy:
    """Every level's stencil, line factors and interpolation weights for one frame."""

    def __init__(self, C, S, E, SE, NE):
        self.levels = []
        while True:
            # the chain factors serve only a lone column: the coarsest level and, with an
            # odd column count, the last one (the strip smoother covers the others)
            cp, inv = np.empty(C.shape), np.empty(C.shape)
            if C.shape[0] % 2 == 1:
                cp[-1:], inv[-1:] = line_factor(C[-1:], S[-1:])
            if C.shape[0] == 1:
                self.levels.append((C, S, E, SE, NE, cp, inv, None, None, None))
                break
            pw, pe = interpolation_weights(C, S, E, SE, NE)
            self.levels.append((C, S, E, SE, NE, cp, inv, strip_factor(C, S, E, SE, NE), pw, pe))
            C, S, E, SE, NE = galerkin(C, S, E, SE, NE, pw, pe)
        # per level: right-hand side, correction, residual (level 0 uses the caller's b, x)
        self._work = [tuple(np.zeros(lv[0].shape) for _ in range(3)) for lv in self.levels]
        n = self.levels[0][0].shape[1]
        self._y0, self._y1 = np.empty(n), np.empty(n)

    def v_cycle(self, b: np.ndarray) -> np.ndarray:
        """One symmetric V(1,1)-cycle from a zero guess: an SPD approximation of A⁻¹ b."""
        x = np.zeros_like(b)
        self._cycle(0, b, x)
        return x

    def _cycle(self, k, b, x):
        C, S, E, SE, NE, cp, inv, f, pw, pe = self.levels[k]
        y0, y1 = self._y0, self._y1
        if pw is None:  # one column: the chain solve is exact
            _relax_column(C, S, E, SE, NE, cp, inv, b, x, 0, y0)
            return
        relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, False, y0, y1)
        res = self._work[k][2]
        residual(C, S, E, SE, NE, b, x, res)
        bc, xc = self._work[k + 1][0], self._work[k + 1][1]
        _restrict(res, pw, pe, bc)
        xc[:] = 0.0
        self._cycle(k + 1, bc, xc)
        _prolong_add(xc, pw, pe, x)
        relax_strips(C, S, E, SE, NE, cp, inv, f, b, x, True, y0, y1)
