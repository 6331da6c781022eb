"""Render the env mid-scan (README picture): the scene view with the B-mode inset that
`render_mode="rgb_array"` gives, with the MotionAwarePolicy driving the robot.

    python scripts/render_scan_view.py [--out docs/figures] [--seconds 4]
"""

import argparse
from pathlib import Path

from russ_sim import paths  # first: picks the headless GL backend before mujoco loads

import cv2

from russ_sim.episode.runner import _segmenters, hand_eye, policy_info
from russ_sim.config import load_task
from russ_sim.envs.scan_env import ScanEnv
from russ_sim.policy import MotionAwarePolicy, Phase


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=paths.ROOT / "docs" / "figures")
    ap.add_argument("--seconds", type=float, default=4.0, help="scan time before the picture")
    args = ap.parse_args()
    cfg = load_task("fast_scan", moves=0, sweep_start_m=0.12)
    env = ScanEnv(config=cfg, render_mode="rgb_array")
    seg, vessel = _segmenters(cfg, env)
    policy = MotionAwarePolicy(cfg, env.camera_intrinsics, hand_eye()[0], seg, None, env.control_dt)
    obs, info = env.reset(seed=0)
    t_scan = None
    while True:
        obs, *_, info = env.step(policy.act(obs, policy_info(info, cfg)))
        if policy.phase is Phase.SCAN and t_scan is None:
            t_scan = obs["time"][0]
        if t_scan is not None and obs["time"][0] - t_scan >= args.seconds:
            break
    args.out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out / "scan_view.png"), env.render()[:, :, ::-1])
    cv2.imwrite(str(args.out / "scan_kinect.png"), obs["rgb"][:, :, ::-1])
    env.close()
    print(args.out / "scan_view.png")


if __name__ == "__main__":
    main()
