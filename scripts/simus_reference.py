"""Physics reference for the twin's B-mode: PyMUST's SIMUS (frequency-domain linear
acoustics, 2-D) images point targets and speckle with a linear array of the paper's probe
class, line by line with a focused transmit and delay-and-sum receive, as a scanner forms
a B-mode. Writes the table the twin's point-spread function is built from
(russ_sim/sensors/data/bmode_psf_simus.json):

  * point targets 5-50 mm deep: axial and lateral FWHM (-6 dB of the envelope), the lateral
    energy profile out to +-6 mm (main lobe, side lobes), the energy within radii of the
    target (what an anechoic lumen of that radius keeps), the target's energy (focal gain);
  * speckle bands (random scatterers) in the middle of the image: speckle FWHM measured
    with russ_sim.sensors.speckle.speckle_size at the simulation's sampling and at the
    twin's 0.1 mm pixels, and the mean level;
  * speckle bands at the image's lateral edge: the level per scanline against the middle
    (the aperture's edge fall-off).

PyMUST is an optional dependency (`pip install -e .[calibration]`), never a run-time one.

    python scripts/simus_reference.py [--out FILE] [--workers 2]      # ~12 min on 2 cores

Probe: PyMUST's Verasonics L11-5v (128 elements, 0.3 mm pitch, 38.4 mm aperture, 7.6 MHz,
77 % bandwidth, 5 mm elevation), the documented array closest to the paper's Cephasonics
CPLA12875 (37.5 mm aperture at 7.6 MHz; its datasheet is not public). Transmit focus and
f-numbers are a scanner's choice (ours): focus at the artery's depth, f/2 transmit,
dynamic f/1.5 receive.
"""

from __future__ import annotations

import argparse
import copy
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

PROBE = "L11-5v"
SPEED_M_S = 1540.0
ATTENUATION_DB_CM_MHZ = 1.2  # the twin's muscle (russ_sim.sensors.ultrasound.TISSUE_ALPHA)
TX_FOCUS_M = 0.015  # at the artery (11.5-14.5 mm under the skin in the twin's arm)
TX_FNUMBER = 2.0
RX_FNUMBER = 1.5
LINE_PITCH_M = 1e-4  # scanlines 0.1 mm apart: the twin's lateral pixel
DZ_M = 2.5e-5  # envelope samples along the beam, 4 per twin pixel
IMAGE_HALF_WIDTH_M = 0.01875  # the twin's 37.5 mm image
POINT_SETS_M = ((0.005, 0.015, 0.025, 0.035, 0.045), (0.010, 0.020, 0.030, 0.040, 0.050))  # 10 mm apart
POINT_HALF_WIDTH_M = 0.006
POINT_WINDOW_M = 0.0045  # half-height of a target's window (its neighbours are 10 mm away)
LUMEN_RADII_M = (0.0015, 0.0025, 0.004)
SPECKLE_DEPTHS_M = (0.005, 0.010, 0.015, 0.025, 0.035, 0.045)
EDGE_DEPTHS_M = (0.010, 0.025, 0.045)
BAND_M = (0.003, 0.005)  # (depth, width) of a measured speckle region
MARGIN_M = (0.001, 0.002)  # scatterers beyond the band: (axial, lateral); side lobes reach them
SCATTERERS_PER_MM2 = 50.0  # a few per resolution cell (0.2 × 0.4 mm): fully developed speckle
PAD_X_M, PAD_Z_M = (-0.025, 0.025), (0.06, 0.06)  # beyond every medium's farthest scatterer
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "russ_sim" / "sensors" / "data" / "bmode_psf_simus.json"


def _param():
    import pymust

    param = pymust.getparam(PROBE)
    param.c = SPEED_M_S
    param.attenuation = ATTENUATION_DB_CM_MHZ
    param.fs = 4 * param.fc
    param.fnumber = RX_FNUMBER
    return param


def _line(args) -> np.ndarray:
    """Complex beamformed (I/Q) samples along the scanline at lateral x_line, depths z."""
    import pymust

    x_line, z, xs, zs, rc = args
    param = _param()
    n = int(param.Nelements)
    elements = (np.arange(n) - (n - 1) / 2) * float(param.pitch)
    # each PyMUST call gets its own copy of the parameters: txdelay and simus store the delays in them
    delays = np.asarray(pymust.txdelayFocused(copy.deepcopy(param), x_line, TX_FOCUS_M), dtype=float).ravel()
    delays[np.abs(elements - x_line) > TX_FOCUS_M / (2 * TX_FNUMBER)] = np.nan  # elements off: the f/2 sub-aperture
    # the sub-aperture fires from t = 0, as a scanner times each line: delays kept from the
    # whole array's focusing law push an off-centre line's echoes late, past the window
    # SIMUS sizes from the medium's depth, and lower them by several dB
    delays -= np.nanmin(delays)
    # Two silent scatterers (rc = 0) far out fix the RF record's length: SIMUS sizes it from
    # the farthest element-scatterer path, and its echo amplitudes fall as the record grows
    # (≈ 1/N, measured: -2.3 dB for a target 8 mm off-centre), which would fake a lateral
    # fall-off and a depth trend.
    xs, zs, rc = np.append(xs, PAD_X_M), np.append(zs, PAD_Z_M), np.append(rc, [0.0, 0.0])
    rf, _ = pymust.simus(xs, zs, rc, delays.reshape(1, -1), copy.deepcopy(param))
    iq = pymust.rf2iq(rf, param)
    das = pymust.dasmtx(1j * np.array(iq.shape), np.full_like(z, x_line), z, delays.reshape(1, -1), copy.deepcopy(param))
    return np.asarray(das @ iq.flatten(order="F")).ravel()


def _image(pool, lines_x: np.ndarray, z: np.ndarray, xs, zs, rc) -> np.ndarray:
    """(len(z), len(lines_x)) complex image; the scanlines are shared out over the workers."""
    cols = pool.map(_line, [(float(x), z, xs, zs, rc) for x in lines_x])
    return np.stack(list(cols), axis=1)


def _fwhm(profile: np.ndarray, step: float) -> float:
    """-6 dB width of an envelope profile around its peak (linear interpolation)."""
    p = profile / profile.max()
    k = int(np.argmax(p))
    lo, hi = k, k
    while lo > 0 and p[lo] > 0.5:
        lo -= 1
    while hi < len(p) - 1 and p[hi] > 0.5:
        hi += 1
    a = lo + (0.5 - p[lo]) / (p[lo + 1] - p[lo])
    b = hi - (0.5 - p[hi]) / (p[hi - 1] - p[hi])
    return float((b - a) * step)


def _psf_speckle_fwhm(psf: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """Speckle FWHM (axial, lateral) that a locally shift-invariant PSF gives: the
    half-width of |R_h|², R_h the PSF's autocorrelation (Wagner et al. 1983), read as
    speckle_size reads a region: at the simulation's sampling, and with the axial lags
    sampled as the twin's 0.1 mm pixels. Noise-free, unlike a finite speckle band."""
    from russ_sim.sensors.speckle import _half_width

    H, W = psf.shape
    spec = np.abs(np.fft.fft2(psf, (2 * H, 2 * W))) ** 2
    acov = np.abs(np.fft.ifft2(spec)) ** 2
    acov = acov / acov[0, 0]
    step = int(round(1e-4 / DZ_M))
    fine = (2 * _half_width(acov[:H, 0]) * DZ_M, 2 * _half_width(acov[0, :W]) * LINE_PITCH_M)
    pixels = (2 * _half_width(acov[:H:step, 0]) * step * DZ_M, fine[1])
    return fine, pixels


def point_targets(pool, sets: tuple[tuple[float, ...], ...] = POINT_SETS_M) -> list[dict]:
    """The point-target rows of the table; `sets`: the depths imaged together (10 mm apart)."""
    lines_x = np.arange(-POINT_HALF_WIDTH_M, POINT_HALF_WIDTH_M + 1e-9, LINE_PITCH_M)
    centre = int(np.argmin(np.abs(lines_x)))
    out = []
    for depths in sets:
        z = np.arange(min(depths) - POINT_WINDOW_M, max(depths) + POINT_WINDOW_M, DZ_M)
        img = _image(pool, lines_x, z, np.zeros(len(depths)), np.asarray(depths), np.ones(len(depths)))
        for d in depths:
            rows = np.flatnonzero(np.abs(z - d) <= POINT_WINDOW_M)
            win = img[rows]
            env = np.abs(win)
            k = int(np.argmax(env[:, centre]))
            energy = env**2
            lateral_energy = energy.sum(axis=0)
            dz_rel = (rows[k] - rows)[:, None] * DZ_M
            r = np.hypot(dz_rel, lines_x[None, :] - lines_x[centre])
            total = float(energy.sum())
            speckle_fine, speckle_pixels = _psf_speckle_fwhm(win)
            out.append({
                "depth_m": float(d),
                "peak_depth_m": float(z[rows[k]]),
                "axial_fwhm_m": _fwhm(env[:, centre], DZ_M),
                "lateral_fwhm_m": _fwhm(env[k], LINE_PITCH_M),
                "energy_db": float(10 * np.log10(total)),
                "speckle_axial_fwhm_m": speckle_fine[0], "speckle_lateral_fwhm_m": speckle_fine[1],
                "speckle_axial_fwhm_0.1mm_m": speckle_pixels[0],
                "lateral_offsets_m": [round(float(x), 6) for x in lines_x - lines_x[centre]],
                "lateral_energy_db": [round(float(v), 2) for v in 10 * np.log10(lateral_energy / lateral_energy.max())],
                "axial_envelope_db": [round(float(v), 2) for v in 20 * np.log10(env[:, centre] / env[k, centre])],
                "axial_offsets_m": [round(float(v), 7) for v in (rows - rows[k]) * DZ_M],
                "energy_outside_radius": {f"{1e3 * rad:.1f}mm": float(energy[r > rad].sum() / total)
                                          for rad in LUMEN_RADII_M},
            })
    return sorted(out, key=lambda p: p["depth_m"])


def _band_medium(depth: float, x_lo: float, x_hi: float, seed: int):
    h = BAND_M[0]
    rng = np.random.default_rng(seed)
    x0, x1 = x_lo - MARGIN_M[1], x_hi + MARGIN_M[1]
    z0, z1 = max(depth - h / 2 - MARGIN_M[0], 1e-3), depth + h / 2 + MARGIN_M[0]
    n = int(round((x1 - x0) * (z1 - z0) * 1e6 * SCATTERERS_PER_MM2))
    return rng.uniform(x0, x1, n), rng.uniform(z0, z1, n), rng.normal(size=n)


def speckle_band(pool, depth: float, seed: int) -> dict:
    from russ_sim.sensors.speckle import speckle_size

    w = BAND_M[1]
    lines_x = np.arange(-w / 2, w / 2 + 1e-9, LINE_PITCH_M)
    z = np.arange(depth - BAND_M[0] / 2, depth + BAND_M[0] / 2, DZ_M)
    xs, zs, rc = _band_medium(depth, lines_x[0], lines_x[-1], seed)
    env = np.abs(_image(pool, lines_x, z, xs, zs, rc))
    fine = speckle_size(env, (DZ_M, LINE_PITCH_M))
    step = int(round(1e-4 / DZ_M))
    pixels = speckle_size(env[::step], (step * DZ_M, LINE_PITCH_M))  # sampled as the twin's 0.1 mm pixels
    return {"depth_m": float(depth), "axial_fwhm_m": float(fine.axial), "lateral_fwhm_m": float(fine.lateral),
            "axial_fwhm_0.1mm_m": float(pixels.axial), "lateral_fwhm_0.1mm_m": float(pixels.lateral),
            "mean_db": float(10 * np.log10(np.mean(env**2))), "scatterers": int(len(xs)), "seed": seed}


def edge_band(pool, depth: float, seed: int, centre_mean_db: float) -> dict:
    w = BAND_M[1]
    lines_x = np.arange(IMAGE_HALF_WIDTH_M - w, IMAGE_HALF_WIDTH_M + 1e-9, LINE_PITCH_M)
    z = np.arange(depth - BAND_M[0] / 2, depth + BAND_M[0] / 2, DZ_M)
    xs, zs, rc = _band_medium(depth, lines_x[0], lines_x[-1], seed)
    env = np.abs(_image(pool, lines_x, z, xs, zs, rc))
    level = 10 * np.log10(np.mean(env**2, axis=0)) - centre_mean_db
    return {"depth_m": float(depth), "lines_x_m": [round(float(x), 6) for x in lines_x],
            "level_db": [round(float(v), 2) for v in level], "seed": seed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"JSON table to write (default {DEFAULT_OUT.name} in the package)")
    ap.add_argument("--workers", type=int, default=2, help="processes the scanlines are shared out over")
    args = ap.parse_args()
    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    import pymust

    from russ_sim.atomic import write_json

    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        points = point_targets(pool)
        print(f"point targets: {time.perf_counter() - t0:.0f} s", flush=True)
        bands = [speckle_band(pool, d, 100 + k) for k, d in enumerate(SPECKLE_DEPTHS_M)]
        print(f"speckle bands: {time.perf_counter() - t0:.0f} s", flush=True)
        by_depth = {b["depth_m"]: b["mean_db"] for b in bands}
        edges = [edge_band(pool, d, 200 + k, by_depth[d]) for k, d in enumerate(EDGE_DEPTHS_M)]
    param = _param()
    table = {
        "simulator": f"PyMUST {getattr(pymust, '__version__', '0.1.9')} SIMUS, 2-D (no elevation focus)",
        "probe": PROBE, "elements": int(param.Nelements), "pitch_m": float(param.pitch),
        "element_width_m": float(param.width), "fc_hz": float(param.fc), "bandwidth_pct": float(param.bandwidth),
        "speed_m_s": SPEED_M_S, "attenuation_db_cm_mhz": ATTENUATION_DB_CM_MHZ, "tx_focus_m": TX_FOCUS_M,
        "tx_fnumber": TX_FNUMBER, "rx_fnumber": RX_FNUMBER, "line_pitch_m": LINE_PITCH_M, "dz_m": DZ_M,
        "scatterers_per_mm2": SCATTERERS_PER_MM2, "band_m": list(BAND_M),
        "point_targets": points, "speckle": bands, "edge": edges,
        "command": "python scripts/simus_reference.py", "wall_s": round(time.perf_counter() - t0),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, table)
    for p in points:
        print(f"point {1e3 * p['depth_m']:4.0f} mm: axial {1e3 * p['axial_fwhm_m']:.3f} mm, lateral "
              f"{1e3 * p['lateral_fwhm_m']:.3f} mm; its speckle: axial {1e3 * p['speckle_axial_fwhm_m']:.3f} "
              f"({1e3 * p['speckle_axial_fwhm_0.1mm_m']:.3f} at 0.1 mm), lateral {1e3 * p['speckle_lateral_fwhm_m']:.3f} mm; "
              f"energy {p['energy_db']:.1f} dB, outside 2.5 mm "
              f"{10 * np.log10(p['energy_outside_radius']['2.5mm']):.1f} dB")
    for b in bands:
        print(f"speckle {1e3 * b['depth_m']:4.0f} mm: axial {1e3 * b['axial_fwhm_m']:.3f} "
              f"({1e3 * b['axial_fwhm_0.1mm_m']:.3f} at 0.1 mm) mm, lateral {1e3 * b['lateral_fwhm_m']:.3f} mm, "
              f"mean {b['mean_db']:.1f} dB")
    for e in edges:
        print(f"edge {1e3 * e['depth_m']:4.0f} mm: level at the last line {e['level_db'][-1]:+.1f} dB, "
              f"1 mm in {e['level_db'][-11]:+.1f} dB")
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
