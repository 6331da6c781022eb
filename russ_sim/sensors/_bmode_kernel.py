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
    amp_table, cos_table, sin_table,
    src_re, src_im, mask,
):
    """Complex echo sources (H, W) along every scanline and the lumen mask."""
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
                continue
            zc = tissue_z[lab_eff]
            refl = 0.0
            if v > 0:
                rr = (zc - z_prev) / (zc + z_prev + 1e-12)
                refl = min(rr * rr, 0.999)
            z_prev = zc
            gain *= (1.0 - refl) * tissue_step_gain[lab_eff]
            h = _hash(int(np.floor(px * 1e4)), int(np.floor(py * 1e4)), int(np.floor(pz * 1e4)), seed)
            amp = amp_table[int(h >> np.uint64(64 - 16))]
            ph = int(h & np.uint64((1 << 12) - 1))
            spec = np.sqrt(refl) * spec_scale if refl > 0.0 else 0.0
            src_re[v, u] = (echo * amp * cos_table[ph] + spec) * gain
            src_im[v, u] = echo * amp * sin_table[ph] * gain
            mask[v, u] = lumen


MANTISSA_BITS = 10


def log2_mantissa_table() -> np.ndarray:
    """log2 of the float32 mantissa on 2^10 levels (max error 0.0014 in log2 ≈ 0.004 dB)."""
    m = 1.0 + (np.arange(1 << MANTISSA_BITS) + 0.5) / (1 << MANTISSA_BITS)
    return np.log2(m).astype(np.float32)


@njit(cache=True, fastmath=True, parallel=True)  # output rows are independent
def _box_rows(a, half, tmp):
    """In place: a[v] ← Σ_{|k| ≤ half} a[v + k] along axis 0 (zero outside); tmp: ≥ H rows.
    The taps are summed directly, each a pass over whole rows (vectorised): a prefix sum
    is a serial chain, slower at these half-widths of 1–2."""
    H, W = a.shape
    for v in prange(H):
        for u in range(W):
            tmp[v, u] = a[v, u]
    for v in prange(H):
        lo = max(0, v - half)
        hi = min(H, v + half + 1)
        for u in range(W):
            a[v, u] = tmp[lo, u]
        for k in range(lo + 1, hi):
            for u in range(W):
                a[v, u] += tmp[k, u]


@njit(cache=True, fastmath=True, inline="always")
def _box_cols(row, half, pad):
    """In place along one row: row[u] ← Σ_{|k| ≤ half} row[u + k] (zero outside); pad:
    W + 2·half scratch. Tap by tap over the whole row, as _box_rows (a prefix sum along
    the row is a serial chain: 0.58× the time of the whole PSF pass, measured)."""
    W = row.shape[0]
    for u in range(half):
        pad[u] = np.float32(0.0)
        pad[W + half + u] = np.float32(0.0)
    for u in range(W):
        pad[half + u] = row[u]
    for u in range(W):
        row[u] = pad[u]
    for k in range(1, 2 * half + 1):
        for u in range(W):
            row[u] += pad[u + k]


@njit(cache=True, fastmath=True, parallel=True)  # rows in blocks on the cores; the same image on one (measured)
def psf_power(src_re, src_im, axial_half, lateral_half, gain, tgc_gain, tmp, power):
    """power = |PSF ⊛ sources|² × TGC², the baseband PSF being three box filters along
    each axis (a Gaussian to within a few per cent — central limit theorem), which costs
    a few additions per pixel instead of a 7 × 13-tap convolution.
    axial_half, lateral_half: half-widths of the boxes; gain: the PSF's total weight;
    tmp: (≥ H, W) float32 scratch. src_re, src_im are overwritten."""
    H, W = src_re.shape
    for _ in range(3):
        _box_rows(src_re, axial_half, tmp)
        _box_rows(src_im, axial_half, tmp)
    n_blocks = 32
    for blk in prange(n_blocks):
        pad = np.empty(W + 2 * lateral_half, dtype=np.float32)
        for v in range(blk * H // n_blocks, (blk + 1) * H // n_blocks):
            rr = src_re[v]
            ri = src_im[v]
            for _ in range(3):
                _box_cols(rr, lateral_half, pad)
                _box_cols(ri, lateral_half, pad)
            g2 = (gain * tgc_gain[v]) ** 2
            pv = power[v]
            for u in range(W):
                pv[u] = (rr[u] * rr[u] + ri[u] * ri[u]) * g2 + np.float32(1e-30)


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
