"""Speckle size of the twin's B-mode (russ_sim.sensors.speckle): the probe pressed at 5 N on
the upper arm above the artery; the muscle beside the lumen, and bands of the image at
increasing depth (bands that cross an interface read larger: the figure is for speckle).

    python scripts/bmode_speckle_size.py
"""

import mujoco
import numpy as np

from russ_sim.control import ControlLoop, Target
from russ_sim.control.scenarios import approach
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.scene import build_model, reset_to_home
from russ_sim.sensors.speckle import envelope_from_bmode, speckle_size
from russ_sim.sensors.ultrasound import UltrasoundConfig, UltrasoundProbe

STATION_X = -0.12  # phantom x: upper arm, no bone right under the face


def main() -> None:
    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    ph = ArmPhantom()
    R, p = phantom_pose(m, d)
    centre = ph.artery_centerline(np.array([STATION_X]))[0]
    point, q = skin_point(ph, R, p, STATION_X, centre[1]), probe_down_quat(R)
    loop = ControlLoop(m, d)
    approach(loop, point, q, 5.0)
    loop.step(Target(point, q, 5.0), n_control=100)
    cfg = UltrasoundConfig()
    frame = UltrasoundProbe(m, cfg).render(d)
    spacing = (cfg.depth / cfg.height, cfg.aperture / cfg.width)
    rows, cols = np.nonzero(frame.vessel_mask)
    muscle = frame.image[rows.min():rows.max(), 20:cols.min() - 20]
    s = speckle_size(envelope_from_bmode(muscle, cfg.dynamic_range), spacing)
    print(f"configured PSF FWHM: axial {1e3 * cfg.axial_resolution:.2f} mm, lateral {1e3 * cfg.lateral_resolution:.2f} mm")
    print(f"muscle beside the lumen ({1e3 * rows.min() * spacing[0]:.0f}-{1e3 * rows.max() * spacing[0]:.0f} mm deep): "
          f"axial {1e3 * s.axial:.2f} mm, lateral {1e3 * s.lateral:.2f} mm")
    band = int(round(0.006 / spacing[0]))
    for top in range(0, cfg.height - band + 1, band):
        region = frame.image[top:top + band]
        black = float(np.mean(region == 0))
        if black > 0.05:
            print(f"  {1e3 * top * spacing[0]:4.0f}-{1e3 * (top + band) * spacing[0]:2.0f} mm: {100 * black:.0f} % black, skipped")
            continue
        s = speckle_size(envelope_from_bmode(region, cfg.dynamic_range), spacing)
        print(f"  {1e3 * top * spacing[0]:4.0f}-{1e3 * (top + band) * spacing[0]:2.0f} mm: "
              f"axial {1e3 * s.axial:.2f} mm, lateral {1e3 * s.lateral:.2f} mm")


if __name__ == "__main__":
    main()
