"""Reinforcement-learning helpers on top of ScanEnv's delta-action mode (scripts/train_rl.py).

`SteerScanTask` wraps a `ScanEnv` made with `action_mode="delta"` into a short,
low-dimensional task for Stable-Baselines3; `make_steer_env` builds the whole thing
(cheap sensors: no RGB-D camera, no stills, B-mode at the decision rate).
"""

from russ_sim.rl.steer import (
    SteerScanTask,
    bmode_vessel_feature,
    evaluate,
    make_steer_env,
    random_policy,
    zero_policy,
)

__all__ = ["SteerScanTask", "bmode_vessel_feature", "evaluate", "make_steer_env", "random_policy", "zero_policy"]
