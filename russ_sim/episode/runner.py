"""One full episode: hand–eye calibration, the env, the MotionAwarePolicy, then the
metrics against ground truth (russ_sim.episode.metrics) and the outputs
(russ_sim.episode.outputs). The policy sees observations and the non-ground-truth part
of `info` only (the oracle ablations excepted); the metrics read ground truth."""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from russ_sim.config import TaskConfig, load_task
from russ_sim.episode.metrics import episode_summary
from russ_sim.episode.outputs import write_outputs

# info keys that carry ground truth: hidden from the policy (tests check it never needs them)
GROUND_TRUTH_INFO = ("phantom_pose", "forearm_pose", "articulation", "part_markers", "phantom_moving", "moves_applied", "contact_force", "vessel_in_view",
                     "vessel_mask", "coupled", "reward_terms", "marker_position", "arm_mask", "robot_mask")


def policy_info(info: dict, config: TaskConfig) -> dict:
    """What the policy may read: sensor data; ground truth only for the oracle ablations."""
    keep = {k: v for k, v in info.items() if k not in GROUND_TRUTH_INFO}
    if config.mask_backend == "oracle":
        keep.update({k: info[k] for k in ("arm_mask", "robot_mask") if k in info})
    if config.oracle_transform:
        keep["phantom_pose"] = info["phantom_pose"]
    return keep


@lru_cache(maxsize=4)
def hand_eye(seed: int = 0, depth_noise: bool = True, tip_offset: tuple = (0.0, 0.0, 0.0),
             joint_offsets: tuple = (0.0,) * 7, link_errors: tuple = (), **camera_errors
             ) -> tuple[np.ndarray, float, float]:
    """(T_base_camera estimate, fit residual m, true error m) from the chessboard
    calibration run in its own twin scene (russ_sim.registration.handeye); camera_errors:
    the device's errors (russ_sim.sensors.errors.camera_errors); tip_offset: the probe
    calibration's error (m, a tuple: the result is cached), which the touched corners carry;
    joint_offsets: the robot's encoder zero offsets (rad, a tuple); link_errors: its link
    frame errors (m, the (8, 3) array flattened to a tuple; empty: none)."""
    from russ_sim.registration import calibrate_in_twin

    offset, dq = np.asarray(tip_offset, dtype=float), np.asarray(joint_offsets, dtype=float)
    links = np.asarray(link_errors, dtype=float).reshape(-1, 3)
    result, T_true = calibrate_in_twin(seed=seed, depth_noise=depth_noise, tip_offset=offset if offset.any() else None,
                                       joint_offsets=dq if dq.any() else None,
                                       link_errors=links if links.any() else None, **camera_errors)
    err = float(np.linalg.norm(result.T_base_camera[:3, 3] - T_true[:3, 3]))
    return result.T_base_camera, float(result.residual), err


class EpisodeResult(NamedTuple):
    summary: dict
    policy: object
    log: dict  # per-step ground-truth and action traces (numpy arrays)


def _segmenters(config: TaskConfig, env):
    from russ_sim.perception import load_arm_segmenter, load_vessel_segmenter

    if config.mask_backend == "oracle":
        seg = None  # the policy reads info["arm_mask"]
    else:
        seg = load_arm_segmenter("arm", config.mask_backend)
    try:
        vessel = load_vessel_segmenter()
    except Exception as exc:  # noqa: BLE001 — reported, never swallowed: stitching falls back
        print(f"russ-sim: no B-mode vessel network ({exc}); Eq. 9 is skipped")
        vessel = None
    return seg, vessel


def run_episode(seed: int = 0, config: TaskConfig | None = None, out_dir: Path | None = None,
                progress: bool = True, record: bool = True, max_sim_s: float | None = None,
                until=None, threads: int = 1, observe=None) -> EpisodeResult:
    """One episode of `config` from `seed`. max_sim_s cuts it short; `until(policy, env)` ends
    it as soon as it returns True (a sweep that needs only part of the episode). threads:
    cores torch and numba may use (russ_sim.threads; 1 when episodes run side by side).
    observe(obs, info) is called after every env step (e.g. russ_sim.golden's frame digests)."""
    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.policy import MotionAwarePolicy
    from russ_sim.threads import set_compute_threads

    config = config or load_task("motion_aware_scan")
    set_compute_threads(threads)
    wall0 = time.perf_counter()
    from russ_sim.sensors.errors import camera_errors, joint_offsets, link_errors, probe_calibration_offset

    tip = tuple(float(x) for x in probe_calibration_offset(config))
    dq = tuple(float(x) for x in joint_offsets(config))
    links = tuple(float(x) for x in link_errors(config).ravel()) if link_errors(config).any() else ()
    T_base_camera, he_residual, he_error = hand_eye(0, config.depth_noise, tip, dq, links, **camera_errors(config))
    env = ScanEnv(config=config)
    seg, vessel = _segmenters(config, env)
    policy = MotionAwarePolicy(config, env.camera_intrinsics, T_base_camera, seg, vessel, env.control_dt)
    obs, info = env.reset(seed=seed)
    wall_start = time.perf_counter()
    limit = min(config.episode_s, max_sim_s or np.inf)
    trace = {k: [] for k in ("time", "contact_force", "probe", "phantom", "marker", "force_cmd", "phase",
                              "vessel_in_view", "moving", "articulation", "part_markers")}
    us_gt = {}  # step time → (vessel fully in view, phantom pose) for the US frames the policy keeps
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=round(limit, 1), unit="sim s", desc="episode", leave=False, mininterval=0.5)
    terminated = truncated = False
    while not policy.done and not (terminated or truncated) and obs["time"][0] < limit:
        if until is not None and until(policy, env):
            break
        n_frames = len(policy.frames)
        action = policy.act(obs, policy_info(info, config))
        if len(policy.frames) > n_frames:  # a frame kept from this observation: its ground truth
            us_gt[policy.frames[-1].time] = (info["vessel_in_view"], info["phantom_pose"].copy(),
                                             info["articulation"].copy())
        obs, _, terminated, truncated, info = env.step(action)
        if observe is not None:
            observe(obs, info)
        t = float(obs["time"][0])
        trace["time"].append(t)
        trace["contact_force"].append(info["contact_force"])
        trace["probe"].append(obs["probe_pose"][:3].copy())
        trace["phantom"].append(info["phantom_pose"].copy())
        trace["articulation"].append(info["articulation"].copy())
        trace["part_markers"].append(info["part_markers"].copy())
        trace["marker"].append(info["marker_position"].copy())
        trace["force_cmd"].append(action[6])
        trace["phase"].append(policy.phase.value)
        trace["vessel_in_view"].append(info["vessel_in_view"])
        trace["moving"].append(info["phantom_moving"])
        if bar is not None and len(trace["time"]) % 10 == 0:
            bar.update(round(t, 1) - bar.n)
            bar.set_postfix_str(policy.phase.value, refresh=False)
    if bar is not None:
        bar.close()
    sim_time = float(obs["time"][0])
    wall_loop = time.perf_counter() - wall_start
    policy.finish_frames()  # the tracked frames' vessel masks: for the volume and Eq. 9, after the scan
    wall_vessel = time.perf_counter() - wall_start - wall_loop
    log = {k: np.array(v) for k, v in trace.items()}
    summary = episode_summary(seed, config, env, policy, log, us_gt, sim_time, wall_loop, time.perf_counter() - wall0,
                              terminated)
    summary["compute_threads"] = threads
    summary["vessel_masks_wall_s"] = wall_vessel
    summary["hand_eye_residual_mm"] = 1e3 * he_residual
    summary["hand_eye_error_mm"] = 1e3 * he_error
    env.close()
    if out_dir is not None:
        write_outputs(Path(out_dir), summary, policy, log, record)
    return EpisodeResult(summary, policy, log)

