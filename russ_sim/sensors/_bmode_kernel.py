"""Compiled per-pixel work of the B-mode synthesiser (see ultrasound.py for the model).

Every scanline is walked from the face down once: tissue lookup, artery override,
reflection/transmission/attenuation accumulated along the beam, tissue-fixed complex
scatterers; then the separable baseband PSF, envelope, TGC and log compression. NumPy
needs ~80 ms for the same arithmetic (temporaries of 206 k pixels each step); one
compiled pass over the pixels is ~10× cheaper.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from russ_sim.phantom._articulation_kernel import rest_point

_AIR, _SKIN, _MUSCLE, _WALL, _BLOOD = 0, 1, 3, 5, 6


GAUSS_BITS = 12


def gaussian_table() -> np.ndarray:
    """(2^12,) float32: the standard normal's quantiles at (i + ½)/2^12, scaled to unit
    variance. A scatterer's in-phase and quadrature parts are two entries picked by
    disjoint bits of its hash: a complex Gaussian scatterer (Rayleigh envelope, uniform
    phase) from 16 KB of table, small enough to stay in a core's L1/L2 cache under the
    random lookups of every pixel."""
    from scipy.special import ndtri

    q = ndtri((np.arange(1 << GAUSS_BITS) + 0.5) / (1 << GAUSS_BITS))
    return (q / np.sqrt(np.mean(q**2))).astype(np.float32)


@njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    """A 64-bit hash of an integer voxel and the seed (same voxel ⇒ same scatterer)."""
    h = (np.uint64(ix) * np.uint64(0x9E3779B97F4A7C15)) ^ (np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F))
    h ^= np.uint64(iz) * np.uint64(0x165667B19E3779F9) + np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
    h ^= h >> np.uint64(31)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    return h


@njit(cache=True, fastmath=True, parallel=True)  # scanlines are independent: prange over them
def scanline_sources(
    face, beam, gap, coupled, depths, compression,
    ct, ct_origin, ct_spacing,
    art_x0, art_dx, art_y, art_z, art_r, art_wall, art_box,
    tissue_z, tissue_step_gain, tissue_echo, seed, echo_scale, spec_scale, reverb,
    gauss_table, cell_inv,
    src_re, src_im, halo, mask, tissue, bend,
):
    """Complex echo sources along every scanline, src[u, halo + v] (scanline-major, the
    layout of psf_image; only rows [halo, halo + H) are written, the caller keeps the rest
    zero), the lumen mask and the tissue label of every pixel (H, W) (0: air, or nothing
    imaged). cell_inv: 1 / the scatterer cell's size (m).
    art_box (n − 1, 4): per centreline segment the y and z bounds of its wall (artery_box):
    points outside skip the interpolation, which is most of the image.
    bend: None for the arm at rest; for a bent arm its packed articulation
    (russ_sim.phantom._articulation_kernel): every lookup point goes back to the rest arm
    first, the anatomy's (and the scatterers') own frame. None compiles without the branch."""
    H = depths.shape[0]
    W = face.shape[0]
    nx, ny, nz = ct.shape
    n_art = art_y.shape[0]
    inv_spacing = 1.0 / ct_spacing
    inv_art_dx = 1.0 / art_dx
    for u in prange(W):
        if not coupled[u]:
            for v in range(H):
                src_re[u, halo + v] = reverb[v]
                src_im[u, halo + v] = 0.0
                mask[v, u] = False
                tissue[v, u] = 0
            continue
        started = False
        blocked = False
        z_prev = tissue_z[_SKIN]
        gain = 1.0  # transmission × attenuation so far
        for v in range(H):
            ls = depths[v] + gap[u] * compression[v]
            px = face[u, 0] + ls * beam[0]
            py = face[u, 1] + ls * beam[1]
            pz = face[u, 2] + ls * beam[2]
            if bend is not None:
                px, py, pz = rest_point(px, py, pz, bend)
            i = int(np.floor((px - ct_origin[0]) * inv_spacing + 0.5))
            j = int(np.floor((py - ct_origin[1]) * inv_spacing + 0.5))
            k = int(np.floor((pz - ct_origin[2]) * inv_spacing + 0.5))
            lab = 0
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                lab = ct[i, j, k]
            if lab == _WALL or lab == _BLOOD:
                lab = _MUSCLE  # the voxelised vessel is replaced by the analytic one
            lumen = False
            t = (px - art_x0) * inv_art_dx
            a = -1
            if lab != _AIR and 0.0 <= t <= n_art - 1:
                a = int(t)
                if a >= n_art - 1:
                    a = n_art - 2
                if not (art_box[a, 0] < py < art_box[a, 1] and art_box[a, 2] < pz < art_box[a, 3]):
                    a = -1
            if a >= 0:
                f = t - a
                cy = art_y[a] + f * (art_y[a + 1] - art_y[a])
                cz = art_z[a] + f * (art_z[a + 1] - art_z[a])
                r = art_r[a] + f * (art_r[a + 1] - art_r[a])
                d2 = (py - cy) * (py - cy) + (pz - cz) * (pz - cz)
                if d2 < r * r:
                    lab = _BLOOD
                    lumen = True
                elif d2 < (r + art_wall) * (r + art_wall):
                    lab = _WALL
            if lab == _AIR:
                if started:
                    blocked = True  # air below tissue reflects everything
                lab_eff = _SKIN  # above the first tissue voxel: the gel/skin contact
                echo = 0.0
            else:
                started = True
                lab_eff = lab
                echo = tissue_echo[lab] * echo_scale
            if blocked:  # nothing below is imaged
                for w in range(v, H):
                    src_re[u, halo + w] = 0.0
                    src_im[u, halo + w] = 0.0
                    mask[w, u] = False
                    tissue[w, u] = 0
                break
            zc = tissue_z[lab_eff]
            refl = 0.0
            if v > 0 and zc != z_prev:  # same impedance: no reflection (skips a division)
                rr = (zc - z_prev) / (zc + z_prev + 1e-12)
                refl = min(rr * rr, 0.999)
            z_prev = zc
            gain *= (1.0 - refl) * tissue_step_gain[lab_eff]
            h = _hash(int(np.floor(px * cell_inv)), int(np.floor(py * cell_inv)), int(np.floor(pz * cell_inv)), seed)
            g_i = gauss_table[int(h >> np.uint64(64 - GAUSS_BITS))]
            g_q = gauss_table[int((h >> np.uint64(64 - 2 * GAUSS_BITS)) & np.uint64((1 << GAUSS_BITS) - 1))]
            spec = np.sqrt(refl) * spec_scale if refl > 0.0 else 0.0
            src_re[u, halo + v] = (echo * g_i + spec) * gain
            src_im[u, halo + v] = echo * g_q * gain
            mask[v, u] = lumen
            tissue[v, u] = lab


def artery_box(y, z, r, wall):
    """(n − 1, 4) y_lo, y_hi, z_lo, z_hi of each centreline segment's wall (radius r + wall),
    widened by 0.1 µm: a point outside is outside the interpolated wall whatever the
    rounding, so skipping the test changes no pixel."""
    reach = np.maximum(r[:-1], r[1:]) + wall + 1e-7
    return np.column_stack([np.minimum(y[:-1], y[1:]) - reach, np.maximum(y[:-1], y[1:]) + reach,
                            np.minimum(z[:-1], z[1:]) - reach, np.maximum(z[:-1], z[1:]) + reach])


MANTISSA_BITS = 10


def log2_mantissa_table() -> np.ndarray:
    """log2 of the float32 mantissa on 2^10 levels (max error 0.0014 in log2 ≈ 0.004 dB)."""
    m = 1.0 + (np.arange(1 << MANTISSA_BITS) + 0.5) / (1 << MANTISSA_BITS)
    return np.log2(m).astype(np.float32)


BLOCK_ROWS = 32  # image rows per PSF block, the vectorised axis: a multiple of the SIMD width (8 or 16 floats)


def padded_rows(height: int) -> int:
    """Rows of the PSF pass's arrays: the image's, rounded up to whole blocks."""
    return -(-height // BLOCK_ROWS) * BLOCK_ROWS


def row_taps(taps: np.ndarray, span: np.ndarray, n_rows: int) -> np.ndarray:
    """(2S + 1, n_rows) float32: the PSF pass's layout of per-row taps (H, 2K + 1) — tap
    k − S of row v at [k, v], zero past the row's span (span (H,), S its largest) and on
    the padding rows."""
    H, n = taps.shape
    K, S = (n - 1) // 2, int(span.max())
    out = np.zeros((2 * S + 1, n_rows), np.float32)
    for v in range(H):
        out[S - span[v]:S + span[v] + 1, v] = taps[v, K - span[v]:K + span[v] + 1]
    return out


def padded(values: np.ndarray, n_rows: int) -> np.ndarray:
    """(n_rows,) float32: per-row values, zero on the padding rows."""
    out = np.zeros(n_rows, np.float32)
    out[: len(values)] = values
    return out


# No fastmath: under it numba's cached code and a fresh compile fuse multiply-adds differently
# (a pixel in ~10^6 moved a grey level), so an image would depend on the disk cache.
@njit(cache=True)
def _psf_block(b, src_re, src_im, axial, lateral, ped_amp, ped_decay, row_gain2, aperture,
               mantissa_log2, dynamic_range, image):
    """Image rows [BLOCK_ROWS·b, BLOCK_ROWS·(b + 1)) ∩ [0, H) of psf_image. The block's
    intermediates are its own arrays, laid out (column, row): the rows are the vectorised
    axis."""
    W = src_re.shape[0]
    Kl = (lateral.shape[0] - 1) // 2
    H = image.shape[0]
    C = BLOCK_ROWS
    v0 = max(np.int64(b), 0) * C  # provably ≥ 0: numba drops the negative-index wrap-around, loads vectorise
    n = min(C, H - v0)
    ax_re = np.zeros((W, C), np.float32)
    ax_im = np.zeros((W, C), np.float32)
    lat_re = np.empty((W, C), np.float32)
    lat_im = np.empty((W, C), np.float32)
    ped_re = np.empty((W, C), np.float32)
    ped_im = np.empty((W, C), np.float32)
    tap = np.empty(C, np.float32)
    tap2 = np.empty(C, np.float32)
    # axial, taps per output row: ax[u, r] = Σ_k axial[k, v0 + r]·src[u, v0 + r + k] (halo-padded)
    for k in range(axial.shape[0]):
        for r in range(C):
            tap[r] = axial[k, v0 + r]
        for u in range(W):
            for r in range(C):
                ax_re[u, r] += tap[r] * src_re[u, v0 + k + r]
                ax_im[u, r] += tap[r] * src_im[u, v0 + k + r]
    # lateral main lobe: the centre tap, then each pair of taps d columns away (zero outside)
    for r in range(C):
        tap[r] = lateral[Kl, v0 + r]
    for u in range(W):
        for r in range(C):
            lat_re[u, r] = tap[r] * ax_re[u, r]
            lat_im[u, r] = tap[r] * ax_im[u, r]
    for d in range(1, Kl + 1):
        for r in range(C):
            tap[r] = lateral[Kl - d, v0 + r]
            tap2[r] = lateral[Kl + d, v0 + r]
        for u in range(d, W):
            for r in range(C):
                lat_re[u, r] += tap[r] * ax_re[u - d, r]
                lat_im[u, r] += tap[r] * ax_im[u - d, r]
        for u in range(W - d):
            for r in range(C):
                lat_re[u, r] += tap2[r] * ax_re[u + d, r]
                lat_im[u, r] += tap2[r] * ax_im[u + d, r]
    # side-lobe pedestal amp·Σ_k decay^|k|·ax[u + k]: a forward and a backward one-pole
    # recursion along the row (O(1) per pixel, any reach)
    dec = np.empty(C, np.float32)
    amp = np.empty(C, np.float32)
    gain = np.empty(C, np.float32)
    for r in range(C):
        dec[r] = ped_decay[v0 + r]
        amp[r] = ped_amp[v0 + r]
        gain[r] = row_gain2[v0 + r]
    acc_re = np.zeros(C, np.float32)
    acc_im = np.zeros(C, np.float32)
    for u in range(W):  # Σ_{k ≥ 0} decay^k ax[u − k]
        for r in range(C):
            acc_re[r] = ax_re[u, r] + dec[r] * acc_re[r]
            acc_im[r] = ax_im[u, r] + dec[r] * acc_im[r]
            ped_re[u, r] = acc_re[r]
            ped_im[u, r] = acc_im[r]
    acc_re[:] = 0.0
    acc_im[:] = 0.0
    for u in range(W - 1, -1, -1):  # + Σ_{k ≥ 1} decay^k ax[u + k]
        for r in range(C):
            ped_re[u, r] = amp[r] * (ped_re[u, r] + dec[r] * acc_re[r])
            ped_im[u, r] = amp[r] * (ped_im[u, r] + dec[r] * acc_im[r])
            acc_re[r] = ax_re[u, r] + dec[r] * acc_re[r]
            acc_im[r] = ax_im[u, r] + dec[r] * acc_im[r]
    for u in range(W):  # its own pass: the sum rounds as a separate add (no fused multiply-add)
        for r in range(C):
            lat_re[u, r] += ped_re[u, r]
            lat_im[u, r] += ped_im[u, r]
    # power × TGC × the apertures' coupled fraction, then log compression from the float32
    # bit pattern: log2 x = exponent + log2(mantissa) (table), no log call per pixel
    power = np.empty(C, np.float32)
    bits = power.view(np.int32)
    db_per_log2 = np.float32(10.0 * np.log10(2.0))
    scale = np.float32(255.0 / dynamic_range)
    dr = np.float32(dynamic_range)
    shift = 23 - MANTISSA_BITS
    for u in range(W):
        for r in range(C):
            power[r] = (lat_re[u, r] * lat_re[u, r] + lat_im[u, r] * lat_im[u, r]) * (gain[r] * aperture[u, v0 + r]) \
                + np.float32(1e-30)
        for r in range(n):
            e = np.float32(((bits[r] >> 23) & 0xFF) - 127)
            l2 = e + mantissa_log2[(bits[r] >> shift) & ((1 << MANTISSA_BITS) - 1)]
            val = (l2 * db_per_log2 + dr) * scale
            image[v0 + r, u] = np.uint8(min(max(val, np.float32(0.0)), np.float32(255.0)))


def check_psf_layout(src_re, src_im, axial, lateral, ped_amp, ped_decay, row_gain2, aperture, image) -> None:
    """Raise ValueError unless the arrays have psf_image's layout (numba does not check
    bounds: a mismatch would read past the arrays)."""
    W, H = image.shape[1], image.shape[0]
    Hp = axial.shape[1]
    want = {"src_re": (W, Hp + axial.shape[0] - 1), "src_im": (W, Hp + axial.shape[0] - 1), "lateral": (lateral.shape[0], Hp),
            "ped_amp": (Hp,), "ped_decay": (Hp,), "row_gain2": (Hp,), "aperture": (W, Hp)}
    got = {"src_re": src_re.shape, "src_im": src_im.shape, "lateral": lateral.shape, "ped_amp": ped_amp.shape,
           "ped_decay": ped_decay.shape, "row_gain2": row_gain2.shape, "aperture": aperture.shape}
    bad = [f"{k} {got[k]} (want {v})" for k, v in want.items() if tuple(got[k]) != v]
    if Hp % BLOCK_ROWS or Hp < H or axial.shape[0] % 2 == 0 or lateral.shape[0] % 2 == 0:
        bad.append(f"taps {axial.shape} / {lateral.shape}: odd tap counts and whole blocks of {BLOCK_ROWS} rows >= {H}")
    if bad:
        raise ValueError("psf_image layout: " + "; ".join(bad))


@njit(cache=True, parallel=True)  # blocks of rows are independent
def psf_image(src_re, src_im, axial, lateral, ped_amp, ped_decay, row_gain2, aperture, mantissa_log2,
              dynamic_range, image):
    """image (H, W) uint8 = log-compressed |PSF ⊛ sources|² × gain over `dynamic_range` dB:
    the baseband PSF separable per depth, axial taps per output row, then per row the
    lateral main lobe and its side-lobe pedestal.
    Scanline-major inputs, rows padded to whole blocks (padded_rows: Hp): src_re, src_im
    (W, Sa + Hp + Sa), each scanline's sources at [Sa, Sa + H) with zeros around; axial
    (2Sa + 1, Hp) and lateral (2Sl + 1, Hp) taps per row (row_taps); ped_amp, ped_decay,
    row_gain2 (Hp,) (the pedestal, the TGC's power gain); aperture (W, Hp) the apertures'
    coupled fraction (aperture_power, transposed); mantissa_log2: log2_mantissa_table().
    No bounds are checked here: check_psf_layout checks the shapes once."""
    for b in prange(axial.shape[1] // BLOCK_ROWS):
        _psf_block(b, src_re, src_im, axial, lateral, ped_amp, ped_decay, row_gain2, aperture, mantissa_log2,
                   dynamic_range, image)


@njit(cache=True)
def aperture_power(coupled, rx_half, tx_half, ext, n_top, out):
    """out[v, u]: the fraction of scanline u's apertures that sends into and hears from the
    tissue — transmit (half-width tx_half px) × receive at row v (rx_half[v] px) — counting
    the elements on the array (the image's columns and `ext` more at each end, those coupled
    as the end column) that are coupled; each aperture is at most the array's width.
    Diffuse echoes after delay-and-sum carry power ∝ the elements summed. The top n_top
    rows of an uncoupled line keep 1: its own face–air reverberation."""
    H, W = out.shape
    n = W + 2 * ext
    csum = np.zeros(n + 1)
    for i in range(n):
        j = min(max(i - ext, 0), W - 1)
        csum[i + 1] = csum[i] + (1.0 if coupled[j] else 0.0)
    txf = np.empty(W)
    tw = min(2 * tx_half + 1, n)
    for u in range(W):
        c = u + ext
        txf[u] = (csum[min(n, c + tx_half + 1)] - csum[max(0, c - tx_half)]) / tw
    for v in range(H):
        h = rx_half[v]
        rw = min(2 * h + 1, n)
        for u in range(W):
            c = u + ext
            f = txf[u] * (csum[min(n, c + h + 1)] - csum[max(0, c - h)]) / rw
            if v < n_top and not coupled[u]:
                f = 1.0
            out[v, u] = f
