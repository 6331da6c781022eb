"""Registration timings (ms, median over repeats): camera cloud, initial CT→camera
registration, re-registration after a move (global initialisation included; goal
≤ 100 ms, the paper 336 ms) and ICP refinement alone.

    python scripts/bench_registration.py [--repeats 10] [--seed 0]

The clouds come from rendered frames of random phantom moves in the paper's range; the
camera pose is the hand–eye estimate (calibrated once at the start, not timed).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import replace

from russ_sim.experiments import rig as rx

import numpy as np

from russ_sim.registration import calibrate_in_twin, camera_cloud, register_ct, reregister
from russ_sim.registration.align import icp, prepare
from russ_sim.registration.motion import MOTION_CONFIG, _prepared_template
from russ_sim.registration.clouds import skin_template
from russ_sim.sensors.camera import SEG_CLASSES
from russ_sim.transforms import make_transform


def _median_ms(times: list[float]) -> float:
    return float(np.median(times) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    he, _ = calibrate_in_twin(seed=a.seed)
    rig = rx.Rig(he.T_base_camera, seed=a.seed)
    rng = np.random.default_rng(a.seed + 1)
    frames = []
    for _ in range(a.repeats):
        rig.random_move(rng)
        f = rig.camera.capture(rig.data, rig.rng, segmentation=True)
        frames.append((f.depth, f.K, f.segmentation == SEG_CLASSES["arm"]))
    rig.place()
    f = rig.camera.capture(rig.data, rig.rng, segmentation=True)
    home = (f.depth, f.K, f.segmentation == SEG_CLASSES["arm"])

    t_cloud, clouds = [], []
    for depth, K, mask in frames:
        t = time.perf_counter()
        clouds.append(camera_cloud(depth, K, mask, he.T_base_camera))
        t_cloud.append(time.perf_counter() - t)
    home_cloud = camera_cloud(*home, he.T_base_camera)

    skin_template()  # the template is sampled once per process (Poisson disk), not per registration
    t_init = []
    for _ in range(max(3, a.repeats // 3)):
        t = time.perf_counter()
        ct = register_ct(home_cloud)
        t_init.append(time.perf_counter() - t)

    reregister(clouds[0], ct.T_base_ct)  # warm-up: the template's voxel grid and features are cached
    t_re, fallback, ok = [], 0, 0
    for c in clouds:
        t = time.perf_counter()
        est = reregister(c, ct.T_base_ct)
        t_re.append(time.perf_counter() - t)
        fallback += est.used_fallback
        ok += est.result.success

    # ICP alone: the fine stage from each result perturbed by 3 mm and 1° about z (a good init).
    target = _prepared_template(skin_template(), MOTION_CONFIG)
    fine = replace(MOTION_CONFIG, icp_distances=MOTION_CONFIG.icp_distances[-1:])
    c1, s1 = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    nudge = make_transform(np.array([[c1, -s1, 0], [s1, c1, 0], [0, 0, 1]]), np.array([0.003, 0.0, 0.0]))
    t_icp = []
    for c in clouds:
        est = reregister(c, ct.T_base_ct)
        source = prepare(c.points, MOTION_CONFIG, features=False)
        t = time.perf_counter()
        icp(source.full, target.full, nudge @ est.result.T_target_source, fine)
        t_icp.append(time.perf_counter() - t)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load {os.getloadavg()[0]:.1f}; "
          f"P_c {int(np.median([len(c.points) for c in clouds]))} pts, template {len(skin_template().points)} pts")
    print(f"camera cloud (bbox, plane fit, height filter, voxel): {_median_ms(t_cloud):7.1f} ms")
    print(f"initial CT->camera registration (FPFH/RANSAC + upright, ICP recorded): {_median_ms(t_init):7.1f} ms")
    print(f"re-registration incl. global init: {_median_ms(t_re):7.1f} ms median, {max(t_re) * 1e3:.1f} ms max "
          f"(goal <= 100 ms; paper 336 ms); {ok}/{len(clouds)} succeeded, {fallback} needed the RANSAC fallback")
    print(f"ICP refinement alone (fine stage): {_median_ms(t_icp):7.1f} ms")
    rig.close()


if __name__ == "__main__":
    main()
