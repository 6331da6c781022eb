"""Side-by-side figure of the twin's B-mode and its physics reference, at the same mm scale
(docs/figures/bmode_vs_simus.png):

  * top: the twin pressed at 5 N above the artery on the upper arm, and SIMUS imaging a
    muscle-like medium (random scatterers, 1.2 dB/cm/MHz) with an anechoic disc of the
    twin's lumen radius at the same depth, through the same probe model (L11-5v class,
    focus 15 mm, f/1.5 receive), TGC for muscle and 60 dB log compression;
  * bottom: point-spread functions at 5, 15, 30 and 45 mm, twin (its row kernels) against
    SIMUS (a point target), envelope in dB.

Needs the `calibration` extra (PyMUST). ~15 min on 2 cores.

    python scripts/bmode_vs_simus_figure.py [--out docs/figures/bmode_vs_simus.png] [--workers 2]
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from russ_sim import paths  # first: picks the headless GL backend before mujoco loads

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import numpy as np

import simus_reference as ref
from russ_sim.control import ControlLoop, Target
from russ_sim.control.scenarios import approach
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.scene import build_model, reset_to_home
from russ_sim.sensors.psf import pedestal_taps, row_kernels
from russ_sim.sensors.ultrasound import UltrasoundConfig, UltrasoundProbe

PX = 1e-4
HALF_WIDTH_M = 0.005  # the B-mode panels: 10 mm wide
TOP_M, BOTTOM_M = 0.005, 0.025
SCATTERERS_PER_MM2 = 15.0  # enough for speckle's look; the calibration itself uses 50
PSF_DEPTHS_M = (0.005, 0.015, 0.030, 0.045)
PSF_HALF_M = (0.001, 0.003)  # (axial, lateral) half-extent of a PSF panel


def twin_frame():
    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    ph = ArmPhantom()
    R, p = phantom_pose(m, d)
    x = -0.12
    centre = ph.artery_centerline(np.array([x]))[0]
    point, q = skin_point(ph, R, p, x, centre[1]), probe_down_quat(R)
    loop = ControlLoop(m, d)
    approach(loop, point, q, 5.0)
    loop.step(Target(point, q, 5.0), n_control=100)
    return UltrasoundProbe(m, UltrasoundConfig()).render(d)


def simus_bmode(pool, lumen_depth: float, lumen_radius: float, seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x0, x1 = -HALF_WIDTH_M - 0.002, HALF_WIDTH_M + 0.002
    z0, z1 = TOP_M - 0.001, BOTTOM_M + 0.001
    n = int((x1 - x0) * (z1 - z0) * 1e6 * SCATTERERS_PER_MM2)
    xs, zs = rng.uniform(x0, x1, n), rng.uniform(z0, z1, n)
    keep = np.hypot(xs, zs - lumen_depth) > lumen_radius
    xs, zs, rc = xs[keep], zs[keep], rng.normal(size=int(keep.sum()))
    lines = np.arange(-HALF_WIDTH_M, HALF_WIDTH_M + 1e-9, PX)
    z = np.arange(TOP_M, BOTTOM_M, ref.DZ_M)
    env = np.abs(ref._image(pool, lines, z, xs, zs, rc))[:: int(round(PX / ref.DZ_M))]  # 0.1 mm pixels
    depth = z[:: int(round(PX / ref.DZ_M))]
    tgc_db = 2 * ref.ATTENUATION_DB_CM_MHZ * 7.6 * depth * 100
    return 20 * np.log10(env + 1e-30) + tgc_db[:, None]


def simus_psf(pool, depth: float) -> np.ndarray:
    lines = np.arange(-PSF_HALF_M[1], PSF_HALF_M[1] + 1e-9, PX)
    z = np.arange(depth - PSF_HALF_M[0], depth + PSF_HALF_M[0], ref.DZ_M)
    env = np.abs(ref._image(pool, lines, z, np.zeros(1), np.array([depth]), np.ones(1)))
    return 20 * np.log10(env / env.max() + 1e-12)


def twin_psf(depth: float) -> np.ndarray:
    """The twin's PSF at `depth`: its row kernels (axial ⊗ lateral + pedestal), envelope in dB,
    resampled to the SIMUS panel's 25 µm rows for display."""
    k = row_kernels((depth,), PX, (0.0, PX))
    reach = int(round(PSF_HALF_M[1] / PX))
    lat = pedestal_taps(float(k.pedestal_amp[0]), float(k.pedestal_decay[0]), reach)
    half = (k.lateral.shape[1] - 1) // 2
    lat[reach - half:reach + half + 1] += k.lateral[0]
    ax = np.asarray(k.axial[0], dtype=float)
    a_half = (len(ax) - 1) // 2
    z_fine = np.arange(-PSF_HALF_M[0], PSF_HALF_M[0], ref.DZ_M)
    ax_fine = np.interp(z_fine / PX, np.arange(-a_half, a_half + 1), ax, left=0.0, right=0.0)
    env = np.abs(np.outer(ax_fine, lat))
    return 20 * np.log10(env / env.max() + 1e-12)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=paths.ROOT / "docs" / "figures" / "bmode_vs_simus.png")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    frame = twin_frame()
    rows, cols = np.nonzero(frame.vessel_mask)
    lumen_depth = rows.mean() * PX
    lumen_radius = np.sqrt(frame.vessel_mask.sum() / np.pi) * PX
    c = int(round(cols.mean()))
    w = int(round(HALF_WIDTH_M / PX))
    twin = frame.image[int(TOP_M / PX):int(BOTTOM_M / PX), c - w:c + w + 1]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        simus_db = simus_bmode(pool, lumen_depth, lumen_radius)
        psfs = [(simus_psf(pool, d), twin_psf(d)) for d in PSF_DEPTHS_M]
    # display: 60 dB, the medium's median level at the twin muscle's median grey
    dr = UltrasoundConfig().dynamic_range
    muscle_grey = float(np.median(frame.image[frame.tissue == 3]))
    top = np.median(simus_db) + dr * (1 - muscle_grey / 255.0)
    simus_img = np.clip(255 * (simus_db - top + dr) / dr, 0, 255)

    fig = plt.figure(figsize=(10, 9.5))
    grid = fig.add_gridspec(3, 4, height_ratios=[2.6, 1, 1])
    extent = [-HALF_WIDTH_M * 1e3, HALF_WIDTH_M * 1e3, BOTTOM_M * 1e3, TOP_M * 1e3]
    for i, (img, title) in enumerate(((twin, "twin (upper arm, 5 N)"), (simus_img, "SIMUS (muscle-like medium, anechoic disc)"))):
        ax = fig.add_subplot(grid[0, 2 * i:2 * i + 2])
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, extent=extent, aspect="equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("lateral (mm)")
        ax.set_ylabel("depth (mm)")
    pe = [-PSF_HALF_M[1] * 1e3, PSF_HALF_M[1] * 1e3, PSF_HALF_M[0] * 1e3, -PSF_HALF_M[0] * 1e3]
    for j, (d, (s, t)) in enumerate(zip(PSF_DEPTHS_M, psfs)):
        for r, (img, who) in enumerate(((t, "twin"), (s, "SIMUS"))):
            ax = fig.add_subplot(grid[1 + r, j])
            ax.imshow(img, cmap="magma", vmin=-50, vmax=0, extent=pe, aspect="auto")
            ax.set_title(f"{who} PSF, {1e3 * d:.0f} mm", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.text(0.5, 0.005, "PSF panels: envelope, 0 to -50 dB; lateral ±3 mm, axial ±1 mm (shared across the row)",
             ha="center", fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"lumen {1e3 * lumen_depth:.1f} mm deep, radius {1e3 * lumen_radius:.2f} mm; "
          f"SIMUS medium {int((2 * HALF_WIDTH_M + 0.004) * (BOTTOM_M - TOP_M + 0.002) * 1e6 * SCATTERERS_PER_MM2)} scatterers")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
