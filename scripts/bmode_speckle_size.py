"""The twin's B-mode against its physics reference: the probe pressed at 5 N above the
artery, speckle size (russ_sim.sensors.speckle) in blocks of muscle 3 mm deep at increasing
depth beside the SIMUS figures the PSF is calibrated to, the mean muscle level over depth
under the TGC preset (no bone or lumen above), and the lumen's haze. Speckle sizes are the
mean over scatterer seeds 0..N−1 (one 3 mm block of one frame is a few hundred speckles:
its estimate scatters by ~10 %); level and lumen are seed 0's.

    python scripts/bmode_speckle_size.py [--x -0.12] [--seeds 4]
"""

import argparse

import mujoco
import numpy as np

from russ_sim.control import ControlLoop, Target
from russ_sim.control.scenarios import approach
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.scene import build_model, reset_to_home
from russ_sim.sensors.psf import load_reference
from russ_sim.sensors.speckle import envelope_from_bmode, speckle_size, uniform_columns
from russ_sim.sensors.ultrasound import UltrasoundConfig, UltrasoundProbe

MUSCLE, BONE = 3, 4
EDGE_PX = 60  # columns left out at each side: the aperture's edge fall-off


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--x", type=float, default=-0.12, help="phantom x of the station (m; upper arm: -0.12)")
    ap.add_argument("--seeds", type=int, default=4, help="scatterer seeds to average the speckle size over (>= 1)")
    args = ap.parse_args()
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    ph = ArmPhantom()
    R, p = phantom_pose(m, d)
    centre = ph.artery_centerline(np.array([args.x]))[0]
    point, q = skin_point(ph, R, p, args.x, centre[1]), probe_down_quat(R)
    loop = ControlLoop(m, d)
    approach(loop, point, q, 5.0)
    loop.step(Target(point, q, 5.0), n_control=100)
    cfg = UltrasoundConfig()
    frames = [UltrasoundProbe(m, UltrasoundConfig(seed=k)).render(d) for k in range(args.seeds)]
    f = frames[0]
    px = cfg.depth / cfg.height
    pts = load_reference()["point_targets"]
    ref_d = [p["peak_depth_m"] for p in pts]
    # muscle with no bone or lumen above it in its scanline (no shadow or enhancement), clear of the edges
    clear = (np.cumsum(f.tissue == BONE, axis=0) == 0) & (np.cumsum(f.vessel_mask, axis=0) == 0)
    inner = np.where(clear, f.tissue, 0)
    inner[:, :EDGE_PX] = inner[:, -EDGE_PX:] = 0
    print(f"depth    twin axial / lateral ({args.seeds} seeds)    SIMUS axial / lateral (mm)")
    for depth in np.arange(0.005, 0.0501, 0.005):
        rows = slice(int(round((depth - 0.0015) / px)), int(round((depth + 0.0015) / px)))
        cols = uniform_columns(inner, MUSCLE, rows)
        ra = 1e3 * np.interp(depth, ref_d, [p["speckle_axial_fwhm_0.1mm_m"] for p in pts])
        rl = 1e3 * np.interp(depth, ref_d, [p["speckle_lateral_fwhm_m"] for p in pts])
        if cols.stop - cols.start < 60:
            print(f"{1e3 * depth:4.0f} mm   (no block of muscle)       {ra:.3f} / {rl:.3f}")
            continue
        sizes = [speckle_size(envelope_from_bmode(g.image[rows, cols], cfg.dynamic_range), (px, px)) for g in frames]
        axial, lateral = np.mean([z.axial for z in sizes]), np.mean([z.lateral for z in sizes])
        print(f"{1e3 * depth:4.0f} mm   {1e3 * axial:.3f} / {1e3 * lateral:.3f} ({cols.stop - cols.start:3d} cols)   "
              f"{ra:.3f} / {rl:.3f}")
    t = f.tissue
    ok = (t == MUSCLE) & (np.cumsum(t == BONE, axis=0) == 0) & (np.cumsum(f.vessel_mask, axis=0) == 0)
    ok[:, :EDGE_PX] = ok[:, -EDGE_PX:] = False
    power = 10 ** ((f.image.astype(float) / 255.0 - 1.0) * cfg.dynamic_range / 10.0)
    levels = []
    for top in np.arange(0.005, 0.045, 0.005):
        rows = slice(int(round(top / px)), int(round((top + 0.005) / px)))
        if ok[rows].sum() > 2000:
            levels.append((top, 10 * np.log10(power[rows][ok[rows]].mean())))
    med = np.median([v for _, v in levels])
    print("muscle level re the median (dB): " + ", ".join(f"{1e3 * a:.0f}-{1e3 * a + 5:.0f} mm {v - med:+.1f}" for a, v in levels))
    lumen = f.image[f.vessel_mask]
    print(f"lumen: {lumen.size} px, {100 * np.mean(lumen == 0):.1f} % pure black, median grey {np.median(lumen):.0f} "
          f"(muscle {np.median(f.image[t == MUSCLE]):.0f})")


if __name__ == "__main__":
    main()
