"""Compiled per-pixel work of the B-mode synthesiser (see ultrasound.py for the model).

Every scanline is walked from the face down once: tissue lookup, artery override,
reflection/transmission/attenuation accumulated along the beam, tissue-fixed complex
scatterers; then the separable baseband PSF, envelope, TGC and log compression. NumPy
needs ~80 ms for the same arithmetic (temporaries of 206 k pixels each step); one
compiled pass over the pixels is ~10× cheaper.
"""

from __future__ import annotations

import numpy as np
from numba import njit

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


@njit(cache=True, fastmath=True)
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
    for u in range(W):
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
            i = int(np.rint((px - ct_origin[0]) / ct_spacing))
            j = int(np.rint((py - ct_origin[1]) / ct_spacing))
            k = int(np.rint((pz - ct_origin[2]) / ct_spacing))
            lab = 0
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                lab = ct[i, j, k]
            if lab == _WALL or lab == _BLOOD:
                lab = _MUSCLE  # the voxelised vessel is replaced by the analytic one
            lumen = False
            t = (px - art_x0) / art_dx
            if lab != _AIR and 0.0 <= t <= n_art - 1:
                a = int(t)
                if a >= n_art - 1:
                    a = n_art - 2
                f = t - a
                cy = art_y[a] + f * (art_y[a + 1] - art_y[a])
                cz = art_z[a] + f * (art_z[a + 1] - art_z[a])
                r = art_r[a] + f * (art_r[a + 1] - art_r[a])
                dist = np.sqrt((py - cy) ** 2 + (pz - cz) ** 2)
                if dist < r:
                    lab = _BLOOD
                    lumen = True
                elif dist < r + art_wall:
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
            src_re[v, u] = (echo * amp * cos_table[ph] + np.sqrt(refl) * spec_scale) * gain
            src_im[v, u] = echo * amp * sin_table[ph] * gain
            mask[v, u] = lumen


@njit(cache=True, fastmath=True)
def psf_log_image(src_re, src_im, psf_axial, psf_lateral, tgc_gain, dynamic_range, out):
    """Separable baseband PSF, envelope, TGC and log compression to uint8.

    Loops run along image rows (contiguous memory) so the compiler vectorises them."""
    H, W = src_re.shape
    ka = psf_axial.shape[0] // 2
    kl = psf_lateral.shape[0] // 2
    tr = np.zeros((H, W), dtype=np.float32)
    ti = np.zeros((H, W), dtype=np.float32)
    for v in range(H):
        for t in range(-ka, ka + 1):
            vv = v - t
            if 0 <= vv < H:
                w = psf_axial[t + ka]
                for u in range(W):
                    tr[v, u] += w * src_re[vv, u]
                    ti[v, u] += w * src_im[vv, u]
    br = np.empty(W, dtype=np.float32)
    bi = np.empty(W, dtype=np.float32)
    scale = np.float32(255.0 / dynamic_range)
    dr = np.float32(dynamic_range)
    for v in range(H):
        for u in range(W):
            br[u] = np.float32(0.0)
            bi[u] = np.float32(0.0)
        for t in range(-kl, kl + 1):
            w = psf_lateral[t + kl]
            lo = max(0, t)
            hi = min(W, W + t)
            for u in range(lo, hi):
                br[u] += w * tr[v, u - t]
                bi[u] += w * ti[v, u - t]
        g2 = tgc_gain[v] * tgc_gain[v]
        for u in range(W):
            # 20·log10(env) = 10·log10(env²): no square root needed.
            db = np.float32(10.0) * np.log10((br[u] * br[u] + bi[u] * bi[u]) * g2 + np.float32(1e-30))
            val = (db + dr) * scale
            out[v, u] = np.uint8(min(max(val, np.float32(0.0)), np.float32(255.0)))
