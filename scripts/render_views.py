"""Render what the twin shows (README pictures): Kinect RGB and depth, and close-ups.

    python scripts/render_views.py [--out assets/renders]

The robot first presses the probe on the arm with 5 N through the impedance controller.
"""

import argparse
from pathlib import Path

from russ_sim import paths  # first: picks the headless GL backend before mujoco loads

import cv2
import mujoco
import numpy as np

from russ_sim.control.scenarios import approach
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.control import ControlLoop
from russ_sim.phantom import ArmPhantom
from russ_sim.scene import build_model, reset_to_home
from russ_sim.scene.render import make_renderer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=paths.ROOT / "docs" / "figures")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    loop = ControlLoop(m, d)
    R, p = phantom_pose(m, d)
    approach(loop, skin_point(ArmPhantom(), R, p, 0.05, 0.0), probe_down_quat(R), 5.0)

    r = make_renderer(m, 384, 512)
    r.update_scene(d, camera="kinect")
    cv2.imwrite(str(args.out / "kinect_rgb.png"), r.render()[:, :, ::-1])
    r.enable_depth_rendering()
    r.update_scene(d, camera="kinect")
    depth = r.render()
    r.disable_depth_rendering()
    near, far = 0.5, 1.6
    vis = (255 * np.clip((far - depth) / (far - near), 0, 1)).astype(np.uint8)
    cv2.imwrite(str(args.out / "kinect_depth.png"), cv2.applyColorMap(vis, cv2.COLORMAP_TURBO))

    r2 = make_renderer(m, 480, 640)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = [0.55, 0.02, 0.12]
    cam.distance, cam.azimuth, cam.elevation = 1.5, 135, -25
    r2.update_scene(d, camera=cam)
    cv2.imwrite(str(args.out / "overview.png"), r2.render()[:, :, ::-1])
    opt = mujoco.MjvOption()
    opt.geomgroup[4] = 1  # show the artery inside the arm
    m.geom_rgba[m.geom("skin").id, 3] = 0.45
    cam.lookat[:] = d.site_xpos[m.site("probe").id]
    cam.distance, cam.azimuth, cam.elevation = 0.28, 120, -20
    r2.update_scene(d, camera=cam, scene_option=opt)
    cv2.imwrite(str(args.out / "probe_on_skin.png"), r2.render()[:, :, ::-1])
    # Sensors: Kinect RGB and noisy depth, B-mode pressed straight and tilted, confidence.
    from russ_sim.sensors import RGBDCamera, UltrasoundProbe, confidence_map, correction_angle

    cam = RGBDCamera(m)
    frame = cam.capture(d, np.random.default_rng(0))
    cam.close()
    dvis = (255 * np.clip((1.6 - frame.depth) / 1.1, 0, 1)).astype(np.uint8)
    dvis[frame.depth == 0] = 0
    cv2.imwrite(str(args.out / "sensor_depth_noisy.png"), cv2.applyColorMap(dvis, cv2.COLORMAP_TURBO))
    panels = []
    for tilt in (0.0, 20.0):
        m2 = build_model()
        d2 = mujoco.MjData(m2)
        reset_to_home(m2, d2)
        loop2 = ControlLoop(m2, d2)
        ph = ArmPhantom()
        c = ph.artery_centerline(np.array([-0.12]))[0]
        q = probe_down_quat(R)
        qx = np.array([np.cos(np.radians(tilt) / 2), np.sin(np.radians(tilt) / 2), 0, 0])
        qt = np.empty(4)
        mujoco.mju_mulQuat(qt, q, qx)
        approach(loop2, skin_point(ph, R, p, -0.12, c[1]), qt, 5.0)
        bm = UltrasoundProbe(m2).render(d2)
        conf = confidence_map(bm.image, method="exact")
        ang = correction_angle(conf)
        cvis = (255 * conf).astype(np.uint8)
        cvis = cv2.cvtColor(cvis, cv2.COLOR_GRAY2BGR)
        h, w = conf.shape
        if ang.valid:
            cv2.line(cvis, (w // 2, 0), (int(ang.barycenter[1]), int(ang.barycenter[0])), (0, 0, 255), 2)
        cv2.putText(cvis, f"theta_c = {np.degrees(ang.theta):+.1f} deg", (8, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 255), 1)
        panels.append(np.hstack([cv2.cvtColor(bm.image, cv2.COLOR_GRAY2BGR), cvis]))
    cv2.imwrite(str(args.out / "bmode_confidence.png"), np.vstack(panels))
    for f in sorted(args.out.glob("*.png")):
        print(f)


if __name__ == "__main__":
    main()
