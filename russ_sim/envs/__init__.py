"""Gymnasium ids of the twin. Importing this registers them; the env class loads lazily
(no MuJoCo import here, so `import russ_sim` stays cheap and picks the GL backend first).

    russ_sim/MotionAwareScan-v0   envs/motion_aware_scan.yaml: random phantom moves in the sweep
    russ_sim/StaticScan-v0        envs/static_scan.yaml: the phantom stays put
"""

import gymnasium as gym

ENV_IDS = {
    "russ_sim/MotionAwareScan-v0": "motion_aware_scan",
    "russ_sim/StaticScan-v0": "static_scan",
}

for _env_id, _task in ENV_IDS.items():
    if _env_id not in gym.registry:
        gym.register(id=_env_id, entry_point="russ_sim.envs.scan_env:ScanEnv", kwargs={"task": _task},
                     disable_env_checker=False)
