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

_AIR, _SKIN, _MUSCLE, _WALL, _BLOOD = 0, 1, 3, 5, 6


AMP_BITS = 16
PHASE_BITS = 12


def scatter_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lookup tables of a complex Gaussian scatterer (Box–Muller): Rayleigh amplitude
    sqrt(−2 ln u) on 2^16 levels, and cos/sin of a uniform phase on 2^12 levels."""
    u = (np.arange(1 << AMP_BITS) + 0.5) / (1 << AMP_BITS)
    phase = 2 * np.pi * (np.arange(1 << PHASE_BITS) + 0.5) / (1 << PHASE_BITS)
    return np.sqrt(-2.0 * np.log(u)), np.cos(phase), np.sin(phase)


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
    art_x0, art_dx, art_y, art_z, art_r, art_wall,
    tissue_z, tissue_step_gain, tissue_echo, seed, echo_scale, spec_scale, reverb,
    amp_table, cos_table, sin_table, cell_inv,
    src_re, src_im, mask, tissue,
):
    """Complex echo sources (H, W) along every scanline, the lumen mask and the tissue label
    of every pixel (0: air, or nothing imaged). cell_inv: 1 / the scatterer cell's size (m)."""
    H = depths.shape[0]
    W = face.shape[0]
    nx, ny, nz = ct.shape
    n_art = art_y.shape[0]
    inv_spacing = 1.0 / ct_spacing
    inv_art_dx = 1.0 / art_dx
    for u in prange(W):
        if not coupled[u]:
            for v in range(H):
                src_re[v, u] = reverb[v]
                src_im[v, u] = 0.0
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
            if lab != _AIR and 0.0 <= t <= n_art - 1:
                a = int(t)
                if a >= n_art - 1:
                    a = n_art - 2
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
            if blocked:
                src_re[v, u] = 0.0
                src_im[v, u] = 0.0
                mask[v, u] = False
                tissue[v, u] = 0
                continue
            zc = tissue_z[lab_eff]
            refl = 0.0
            if v > 0:
                rr = (zc - z_prev) / (zc + z_prev + 1e-12)
                refl = min(rr * rr, 0.999)
            z_prev = zc
            gain *= (1.0 - refl) * tissue_step_gain[lab_eff]
            h = _hash(int(np.floor(px * cell_inv)), int(np.floor(py * cell_inv)), int(np.floor(pz * cell_inv)), seed)
            amp = amp_table[int(h >> np.uint64(64 - 16))]
            ph = int(h & np.uint64((1 << 12) - 1))
            spec = np.sqrt(refl) * spec_scale if refl > 0.0 else 0.0
            src_re[v, u] = (echo * amp * cos_table[ph] + spec) * gain
            src_im[v, u] = echo * amp * sin_table[ph] * gain
            mask[v, u] = lumen
            tissue[v, u] = lab


MANTISSA_BITS = 10


def log2_mantissa_table() -> np.ndarray:
    """log2 of the float32 mantissa on 2^10 levels (max error 0.0014 in log2 ≈ 0.004 dB)."""
    m = 1.0 + (np.arange(1 << MANTISSA_BITS) + 0.5) / (1 << MANTISSA_BITS)
    return np.log2(m).astype(np.float32)


@njit(cache=True, fastmath=True, parallel=True)  # output rows are independent
def _axial_fir(a, taps, span, tmp):
    """In place: a[v] ← Σ_k taps[v, k]·a[v + k − K] along axis 0 (zero outside), each output
    row with its own taps (the PSF's depth dependence) over |k − K| ≤ span[v] (the rest
    are negligible); taps: (H, 2K + 1); tmp: (≥ H, W)."""
    H, W = a.shape
    K = (taps.shape[1] - 1) // 2
    for v in prange(H):
        for u in range(W):
            tmp[v, u] = a[v, u]
    for v in prange(H):
        for u in range(W):
            a[v, u] = np.float32(0.0)
        for k in range(K - span[v], K + span[v] + 1):
            j = v + k - K
            if 0 <= j < H:
                w = taps[v, k]
                for u in range(W):
                    a[v, u] += w * tmp[j, u]


@njit(cache=True, fastmath=True, parallel=True)  # output rows are independent
def _lateral_fir(src, taps, span, out):
    """out[v, u] = Σ_k taps[v, k]·src[v, u + k − K] (zero outside the row), |k − K| ≤ span[v]:
    one whole-row pass per tap pair, on the 2-D arrays (a per-row padded copy is 2× slower)."""
    H, W = src.shape
    K = (taps.shape[1] - 1) // 2
    for v in prange(H):
        c = taps[v, K]
        for u in range(W):
            out[v, u] = c * src[v, u]
        for d in range(1, span[v] + 1):
            wl = taps[v, K - d]
            wr = taps[v, K + d]
            for u in range(d, W):
                out[v, u] += wl * src[v, u - d]
            for u in range(W - d):
                out[v, u] += wr * src[v, u + d]


_PED_LANES = 16  # recursions run side by side: 8 rows × (real, imaginary)


@njit(cache=True, fastmath=True, parallel=True)  # blocks of rows are independent
def _lateral_pedestal(src_re, src_im, ped_amp, ped_decay, out_re, out_im):
    """out[v, u] += ped_amp[v]·Σ_k ped_decay[v]^|k|·src[v, u + k] for the real and imaginary
    parts: a forward and a backward one-pole recursion along each row (O(1) per pixel, any
    reach). The recursion is serial along the row, so 8 rows' real and imaginary parts run
    side by side on a transposed copy (vectorised across the lanes)."""
    H, W = src_re.shape
    rows = _PED_LANES // 2
    n_blocks = (H + rows - 1) // rows
    for b in prange(n_blocks):
        v0 = b * rows
        n = min(rows, H - v0)
        buf = np.zeros((W, _PED_LANES), dtype=np.float32)
        acc_f = np.empty((W, _PED_LANES), dtype=np.float32)
        d = np.zeros(_PED_LANES, dtype=np.float32)
        amp = np.zeros(_PED_LANES, dtype=np.float32)
        for r in range(n):
            d[2 * r] = d[2 * r + 1] = ped_decay[v0 + r]
            amp[2 * r] = amp[2 * r + 1] = ped_amp[v0 + r]
            for u in range(W):
                buf[u, 2 * r] = src_re[v0 + r, u]
                buf[u, 2 * r + 1] = src_im[v0 + r, u]
        acc = np.zeros(_PED_LANES, dtype=np.float32)
        for u in range(W):  # Σ_{k ≥ 0} d^k src[u − k]
            for r in range(_PED_LANES):
                acc[r] = buf[u, r] + d[r] * acc[r]
                acc_f[u, r] = acc[r]
        acc[:] = 0.0
        for u in range(W - 1, -1, -1):  # + Σ_{k ≥ 1} d^k src[u + k]
            for r in range(_PED_LANES):
                acc_f[u, r] = amp[r] * (acc_f[u, r] + d[r] * acc[r])
                acc[r] = buf[u, r] + d[r] * acc[r]
        for r in range(n):
            if amp[2 * r] > 0:
                for u in range(W):
                    out_re[v0 + r, u] += acc_f[u, 2 * r]
                    out_im[v0 + r, u] += acc_f[u, 2 * r + 1]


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


@njit(cache=True, fastmath=True, parallel=True)  # output rows are independent
def psf_power(src_re, src_im, axial_taps, axial_span, lateral_taps, lateral_span, ped_amp, ped_decay, row_gain2,
              aperture, tmp, out_re, out_im, power):
    """power = |PSF ⊛ sources|² × gain: the baseband PSF separable per depth, axial taps
    per output row, then per row the lateral main lobe and its side-lobe pedestal.
    axial_taps (H, 2Ka + 1), lateral_taps (H, 2Kl + 1) and the half-widths that matter
    (axial_span, lateral_span: (H,) int); ped_amp, ped_decay (H,); row_gain2: (H,) power
    gain (TGC); aperture: (H, W) the apertures' coupled fraction (aperture_power); tmp:
    (≥ H, W), out_re, out_im: (H, W) float32 scratch. src_re, src_im are overwritten."""
    H, W = src_re.shape
    _axial_fir(src_re, axial_taps, axial_span, tmp)
    _axial_fir(src_im, axial_taps, axial_span, tmp)
    _lateral_fir(src_re, lateral_taps, lateral_span, out_re)
    _lateral_fir(src_im, lateral_taps, lateral_span, out_im)
    _lateral_pedestal(src_re, src_im, ped_amp, ped_decay, out_re, out_im)
    for v in prange(H):
        g = row_gain2[v]
        for u in range(W):
            power[v, u] = (out_re[v, u] * out_re[v, u] + out_im[v, u] * out_im[v, u]) * (g * aperture[v, u]) + np.float32(1e-30)


@njit(cache=True)
def log_compress(power_bits, mantissa_log2, dynamic_range, out):
    """out = uint8 of 10·log10(power) over `dynamic_range` dB, from the float32 bit pattern:
    log2 x = exponent + log2(mantissa) (table), which avoids a log call per pixel."""
    H, W = power_bits.shape
    db_per_log2 = np.float32(10.0 * np.log10(2.0))
    scale = np.float32(255.0 / dynamic_range)
    dr = np.float32(dynamic_range)
    shift = 23 - MANTISSA_BITS
    for v in range(H):
        for u in range(W):
            b = power_bits[v, u]
            e = np.float32(((b >> 23) & 0xFF) - 127)
            l2 = e + mantissa_log2[(b >> shift) & ((1 << MANTISSA_BITS) - 1)]
            val = (l2 * db_per_log2 + dr) * scale
            out[v, u] = np.uint8(min(max(val, np.float32(0.0)), np.float32(255.0)))
