"""The B-mode's depth-dependent point-spread function, built from a physics reference.

`data/bmode_psf_simus.json` is PyMUST's SIMUS imaging point targets and speckle with a
linear array of the paper's probe class (L11-5v: 128 elements, 0.3 mm pitch, 7.6 MHz, 77 %
bandwidth), focused transmit at 15 mm (f/2), dynamic f/1.5 receive, in muscle-like
attenuation (1.2 dB/cm/MHz, which lowers the echo's centre frequency with depth);
`scripts/simus_reference.py` regenerates it. From it, per image row (depth):

  * axial taps: a sampled Gaussian whose speckle on the 0.1 mm pixel grid has the FWHM
    that SIMUS's point-target PSF at that depth gives on the same grid;
  * lateral taps: a Gaussian main lobe (±LATERAL_HALF px) whose speckle, with the pedestal,
    has the FWHM of SIMUS's PSF at that depth; the side lobes beyond as a two-sided
    exponential pedestal ε·decay^|k| carrying the same fraction of the energy with the
    same mean offset as the point target's lateral energy profile (a recursive filter:
    O(1) per pixel, where a 121-tap filter would cost 8× the whole frame);
  * the aperture's edge fall-off: the power of diffuse echoes after delay-and-sum goes as
    the elements a scanline sums, so the receive (f-number at each depth) and transmit
    (f-number at the focus) apertures the array's end cuts off lower it — and so do
    elements off the skin (aperture_power in the kernel, per frame). SIMUS's speckle level
    on the last 5 mm of scanlines at 10, 25 and 45 mm fits that law with exponent 0.99
    (`edge_fall_off_exponent`; each line's level is a 3 mm-deep mean, ±1-2 dB of speckle).

The kernels are tabulated once per probe configuration (`row_kernels`, cached) and
interpolated linearly in depth between the reference's depths (clamped outside).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

REFERENCE_PATH = Path(__file__).resolve().parent / "data" / "bmode_psf_simus.json"
AXIAL_HALF = 4  # taps either side: the deepest rows' Gaussian is σ ≈ 1.7 px
LATERAL_HALF = 8  # main lobe and first side lobes as taps; the rest as the pedestal
# speckle FWHMs a depth-independent Gaussian can be set to on 0.1 mm pixels (UltrasoundConfig)
AXIAL_FWHM_RANGE_M = (1.1e-4, 4.5e-4)  # what 2·AXIAL_HALF + 1 taps reach
LATERAL_FWHM_RANGE_M = (1.2e-4, 2.355 * LATERAL_HALF / 3 * 1e-4)  # ±3σ within the taps


@dataclass(frozen=True)
class RowKernels:
    """Per image row: axial taps (H, 2·AXIAL_HALF + 1), lateral taps (H, 2·LATERAL_HALF + 1),
    the side-lobe pedestal ε·decay^|k| (its amplitude and decay per pixel), and the array's
    apertures in pixels (for the edge fall-off and partial coupling: aperture_power). Each
    row's 2-D kernel has unit energy (the TGC then sets the level)."""

    axial: np.ndarray
    lateral: np.ndarray
    pedestal_amp: np.ndarray
    pedestal_decay: np.ndarray
    rx_half_px: np.ndarray  # (H,) receive aperture's half-width at each row (f-number), px
    tx_half_px: int  # transmit sub-aperture's half-width (f-number at the focus), px
    array_ext_px: int  # elements beyond the image's outer columns at each end, px


@lru_cache(maxsize=4)
def load_reference(path: str | Path = REFERENCE_PATH) -> dict:
    """The SIMUS reference table (see scripts/simus_reference.py for what it holds)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"B-mode PSF reference {path} is missing; regenerate it with "
                                "`python scripts/simus_reference.py` (needs the `calibration` extra)")
    table = json.loads(path.read_text())
    for key in ("point_targets", "speckle", "edge", "line_pitch_m"):
        if key not in table:
            raise ValueError(f"{path} has no {key!r}: not a B-mode PSF reference table")
    return table


def discrete_speckle_fwhm(taps: np.ndarray) -> float:
    """Speckle FWHM (samples) that `speckle_size` reads, in expectation, off white complex
    scatterers on the sample grid filtered by `taps`: the lag where the intensity
    autocovariance |R_h|² (R_h: the taps' autocorrelation) falls to half, linearly
    interpolated between integer lags, as speckle_size interpolates."""
    h = np.asarray(taps, dtype=float)
    r = np.correlate(h, h, mode="full")[len(h) - 1:]
    c = (r / r[0]) ** 2
    below = np.nonzero(c <= 0.5)[0]
    if len(below) == 0:
        raise ValueError("taps too wide for their length: the autocovariance never falls to half")
    k = int(below[0])
    return 2.0 * (k - 1 + (c[k - 1] - 0.5) / (c[k - 1] - c[k]))


def gaussian_taps(sigma_px: float, half: int) -> np.ndarray:
    u = np.arange(-half, half + 1, dtype=float)
    return np.exp(-0.5 * (u / sigma_px) ** 2)


def axial_taps_for_speckle(fwhm_px: float, half: int = AXIAL_HALF) -> np.ndarray:
    """Sampled Gaussian taps (peak 1) whose discrete speckle FWHM is `fwhm_px`."""
    lo, hi = 0.2, half / 2.0 + 0.5
    f_lo, f_hi = discrete_speckle_fwhm(gaussian_taps(lo, half)), discrete_speckle_fwhm(gaussian_taps(hi, half))
    if not f_lo <= fwhm_px <= f_hi:
        raise ValueError(f"axial speckle FWHM {fwhm_px:.2f} px is outside what {2 * half + 1} taps give "
                         f"({f_lo:.2f}-{f_hi:.2f} px)")
    sigma = brentq(lambda s: discrete_speckle_fwhm(gaussian_taps(s, half)) - fwhm_px, lo, hi, xtol=1e-6)
    return gaussian_taps(sigma, half)


def pedestal_taps(eps: float, decay: float, half: int) -> np.ndarray:
    """The side-lobe pedestal ε·decay^|k| on |k| ≤ half (it extends beyond, in the kernel)."""
    return eps * decay ** np.abs(np.arange(-half, half + 1, dtype=float))


def _pedestal_reach(decay: float, half: int) -> int:
    """Taps either side until the pedestal is −80 dB of its amplitude (just the main lobe's
    without a decaying pedestal)."""
    return half + (int(np.ceil(np.log(1e-4) / np.log(decay))) if 0 < decay < 1 else 0)


def _full_lateral(sigma: float, eps: float, decay: float, reach: int) -> np.ndarray:
    return gaussian_taps(sigma, reach) + pedestal_taps(eps, decay, reach)


def lateral_kernel(offsets_px: np.ndarray, energy_db: np.ndarray, speckle_fwhm_px: float,
                   half: int = LATERAL_HALF) -> tuple[np.ndarray, float, float]:
    """(main-lobe taps on ±half, pedestal amplitude ε, pedestal decay) for a lateral energy
    profile (dB, integer pixel offsets) and a speckle FWHM: the pedestal ε·decay^|k| carries
    the profile's energy beyond ±half (the same fraction of the total) with the same
    energy-weighted mean offset; the main lobe is a Gaussian whose width gives, with the
    pedestal, the speckle FWHM (the profile's own core is wider: it sums the PSF over depth)."""
    offsets_px = np.asarray(offsets_px, dtype=int)
    energy = 10.0 ** (np.asarray(energy_db, dtype=float) / 10.0)
    tail = np.abs(offsets_px) > half
    frac = float(energy[tail].sum() / energy.sum())
    m = float(np.sum(np.abs(offsets_px[tail]) * energy[tail]) / energy[tail].sum())
    # an exponential tail beyond K = half: mean offset K + 1 + d²/(1 − d²)
    d2 = np.clip((m - half - 1) / (m - half), 1e-6, 0.995)
    decay = float(np.sqrt(d2))
    reach = _pedestal_reach(decay, half)

    def eps_for(sigma: float) -> float:
        def excess(eps: float) -> float:
            k = _full_lateral(sigma, eps, decay, reach)
            return float(np.sum(k[np.abs(np.arange(-reach, reach + 1)) > half] ** 2) / np.sum(k**2)) - frac
        return brentq(excess, 0.0, 1.0, xtol=1e-9) if excess(1.0) > 0 else 1.0

    def fwhm_error(sigma: float) -> float:
        return discrete_speckle_fwhm(_full_lateral(sigma, eps_for(sigma), decay, reach)) - speckle_fwhm_px

    sigma = brentq(fwhm_error, 0.3, half / 3.0 + 0.5, xtol=1e-5)
    eps = eps_for(sigma)
    return gaussian_taps(sigma, half), eps, decay


def kernel_energy(axial: np.ndarray, lateral: np.ndarray, ped_amp: float, ped_decay: float) -> float:
    """Energy of the separable kernel: axial taps ⊗ (lateral taps + the pedestal ε·decay^|k|, all k)."""
    half = (len(lateral) - 1) // 2
    reach = _pedestal_reach(ped_decay, half)
    full = np.zeros(2 * reach + 1)
    full[reach - half:reach + half + 1] = lateral
    if ped_amp > 0:
        full += pedestal_taps(ped_amp, ped_decay, reach)
    return float(np.sum(np.asarray(axial, dtype=float) ** 2) * np.sum(full**2))


TAP_FLOOR = 1e-3  # taps below this fraction of a row's largest are skipped (< −60 dB)


def tap_spans(taps: np.ndarray, floor: float = TAP_FLOOR) -> np.ndarray:
    """(H,) half-width of each row's taps that matter: the outermost |k − K| with a tap
    ≥ floor × the row's largest."""
    t = np.abs(np.asarray(taps, dtype=float))
    K = (t.shape[1] - 1) // 2
    big = t >= floor * t.max(axis=1, keepdims=True)
    dist = np.abs(np.arange(t.shape[1]) - K)
    return np.where(big, dist[None, :], 0).max(axis=1).astype(np.int64)


def _aperture_fraction(x: np.ndarray, width: np.ndarray | float, array_half: float) -> np.ndarray:
    """Fraction of an aperture of `width` centred on scanline x that lies on the array
    (|element position| ≤ array_half); the aperture is at most the array's width."""
    w = np.clip(np.asarray(width, dtype=float), 1e-6, 2 * array_half)
    lo, hi = x - w / 2, x + w / 2
    return np.clip(np.minimum(hi, array_half) - np.maximum(lo, -array_half), 0, None) / w


def edge_fall_off_geometry_db(ref: dict, depth: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(depth, lateral) level (dB) from the apertures the array cuts off: 10·log10 of the
    receive (f-number at each depth) and transmit (f-number at the focus) apertures'
    fractions on the array. Diffuse echoes after delay-and-sum carry power ∝ the elements
    summed; `edge_fall_off_db` scales this by the exponent fitted to SIMUS."""
    half = ref["elements"] * ref["pitch_m"] / 2
    z = np.asarray(depth, dtype=float)[:, None]
    x = np.abs(np.asarray(lateral, dtype=float))[None, :]
    rx = _aperture_fraction(x, z / ref["rx_fnumber"], half)
    tx = _aperture_fraction(x, ref["tx_focus_m"] / ref["tx_fnumber"], half)
    return 10 * np.log10(np.maximum(rx * tx, 1e-6))


@lru_cache(maxsize=4)
def edge_fall_off_exponent(path: str | Path = REFERENCE_PATH) -> tuple[float, float]:
    """(γ, rms dB): the exponent on the geometric fall-off fitted (least squares) to SIMUS's
    edge bands' per-scanline levels, and the fit's residual."""
    ref = load_reference(path)
    g, y = [], []
    for e in ref["edge"]:
        g.append(edge_fall_off_geometry_db(ref, np.array([e["depth_m"]]), np.asarray(e["lines_x_m"]))[0])
        y.append(np.asarray(e["level_db"], dtype=float))
    g, y = np.concatenate(g), np.concatenate(y)
    gamma = float(np.dot(g, y) / np.dot(g, g))
    return gamma, float(np.sqrt(np.mean((y - gamma * g) ** 2)))


def edge_fall_off_db(ref: dict, depth: np.ndarray, lateral: np.ndarray, path: str | Path = REFERENCE_PATH) -> np.ndarray:
    """The aperture's edge fall-off (dB, ≤ 0) at image rows `depth` and scanlines `lateral`."""
    return edge_fall_off_exponent(path)[0] * edge_fall_off_geometry_db(ref, depth, lateral)


def _interp_rows(depths_m: np.ndarray, ref_depths: np.ndarray, values: np.ndarray) -> np.ndarray:
    """values (n_ref, ...) linearly interpolated at each row's depth (clamped)."""
    order = np.argsort(ref_depths)
    ref_depths, values = ref_depths[order], values[order]
    t = np.clip(np.interp(depths_m, ref_depths, np.arange(len(ref_depths))), 0, len(ref_depths) - 1)
    i = np.minimum(np.floor(t).astype(int), len(ref_depths) - 2)
    w = (t - i).reshape((-1,) + (1,) * (values.ndim - 1))
    return (1 - w) * values[i] + w * values[i + 1]


@lru_cache(maxsize=4)
def row_kernels(depths_m: tuple[float, ...], dz: float, lateral_m: tuple[float, ...],
                path: str | Path = REFERENCE_PATH) -> RowKernels:
    """The kernels of image rows at `depths_m` (below the element face; rows dz apart) and
    scanlines at lateral positions `lateral_m` (from the aperture's centre)."""
    ref = load_reference(path)
    depths = np.asarray(depths_m, dtype=float)
    lat = np.abs(np.asarray(lateral_m, dtype=float))
    dx = float(ref["line_pitch_m"])
    if len(lat) > 1 and not np.isclose(np.median(np.abs(np.diff(lateral_m))), dx, rtol=0.02):
        raise ValueError(f"the reference's scanlines are {1e3 * dx:.3f} mm apart; the image's are "
                         f"{1e3 * np.median(np.abs(np.diff(lateral_m))):.3f} mm: regenerate the reference for this probe")
    if not np.isclose(dz, 1e-4, rtol=0.02):
        raise ValueError(f"the axial taps are fitted on 0.1 mm pixels, the image's are {1e3 * dz:.3f} mm")

    # axial: the speckle FWHM the point targets' PSF gives at 0.1 mm sampling
    pts = ref["point_targets"]
    p_depth = np.array([p["peak_depth_m"] for p in pts])
    axial_ref = np.stack([axial_taps_for_speckle(p["speckle_axial_fwhm_0.1mm_m"] / dz) for p in pts])
    # lateral: main lobe to the PSF's speckle FWHM, pedestal to its energy profile's tail
    lat_ref, ped_ref = [], []
    for p in pts:
        offsets = np.rint(np.asarray(p["lateral_offsets_m"]) / dx).astype(int)
        taps, eps, decay = lateral_kernel(offsets, np.asarray(p["lateral_energy_db"]), p["speckle_lateral_fwhm_m"] / dx)
        lat_ref.append(taps)
        ped_ref.append((eps, decay))
    lat_ref = np.stack(lat_ref)
    ped_ref = np.array(ped_ref, dtype=float)

    axial = _interp_rows(depths, p_depth, axial_ref)
    lateral = _interp_rows(depths, p_depth, lat_ref)
    ped = _interp_rows(depths, p_depth, ped_ref)
    ped_amp, ped_decay = ped[:, 0], ped[:, 1]
    scale = np.array([kernel_energy(a, b, e, q) for a, b, e, q in zip(axial, lateral, ped_amp, ped_decay)]) ** -0.5
    lateral = lateral * scale[:, None]
    ped_amp = ped_amp * scale

    array_half = ref["elements"] * ref["pitch_m"] / 2
    image_half = float(lat.max()) + dx / 2
    rx_half = np.rint(np.minimum(depths / ref["rx_fnumber"], 2 * array_half) / 2 / dx).astype(np.int64)
    tx_half = int(round(ref["tx_focus_m"] / ref["tx_fnumber"] / 2 / dx))
    ext = max(0, int(round((array_half - image_half) / dx)))
    return RowKernels(axial.astype(np.float32), lateral.astype(np.float32), ped_amp.astype(np.float32),
                      ped_decay.astype(np.float32), rx_half, tx_half, ext)
