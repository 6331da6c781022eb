"""The paper's Sec. IV experiments as sweeps: how each is split into episodes, what one
episode runs, and (in report.py) how the results are tabulated against the paper.

Every episode is a pure function of (experiment, seed, params, settings, tiny): the same
seeds give the same results on the local pool and on Ray. `settings` (`russ-sim sweep --set`
and one arm of `--grid`) are TaskConfig fields for the experiments that run env episodes
(`confidence`, `motion`, `stitching`) and the experiment's own settings otherwise. Ground
truth is read for the metrics only; the pipeline under test (policy, registration,
segmenter) never sees it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# seeds of the held-out renders and scenes: apart from the training data (render seeds
# 1–4, eval-seg 1001+) and from the tests
SEED_BASE = 2000


@dataclass(frozen=True)
class Experiment:
    name: str
    summary: str
    paper: str  # the paper's setting and result (docs/paper.md)
    default_episodes: int
    episodes: Callable[[int, bool], list[dict]]  # (n, tiny) → specs {"key", "seed", "params"}
    run: Callable[[dict, bool], tuple[dict, dict]]  # (spec, tiny) → (result, resolved settings)
    # env episodes: (spec, tiny) → (task, TaskConfig overrides, stop condition); None: not an env experiment
    task: Callable[[dict, bool], tuple[str, dict, Callable | None]] | None = None
    fixed: tuple[str, ...] = ()  # TaskConfig fields the experiment sets per episode (not settable)
    own: tuple[str, ...] = ()  # the experiment's own settings (names in own_settings())


# Settings of the experiments that run no env episode: name → (type, rule, what it is).
# registration_frames takes the TaskConfig field's type and rule.
def own_settings() -> dict:
    from russ_sim.config import FIELD_TYPES, RULES, number

    return {"images": (int, number(1, why="held-out renders per episode"), "renders per episode"),
            "registration_frames": (int, RULES["registration_frames"], "depth frames averaged into P_c"),
            **{k: (FIELD_TYPES[k], RULES[k], what) for k, what in DEVICE_SETTINGS.items()}}


# The camera's device errors the ICP experiments take (TaskConfig fields; docs/errors.md).
DEVICE_SETTINGS = {"error_profile": "ideal or realistic device errors",
                   "depth_bias_mm": "the Kinect's systematic depth field (null: the profile's)",
                   "depth_incidence": "depth noise growing with the incidence angle (null: the profile's)",
                   "depth_flying_pixels": "share of depth-edge pixels kept as flying pixels (null: the profile's)",
                   "depth_multipath_mm": "multipath depth error at concave junctions, mm (null: the profile's)",
                   "rgb_extrinsic_deg": "colour-to-depth registration rotation error, deg (null: the profile's)",
                   "rgb_exposure_ms": "colour exposure, ms (null: the profile's; the rig's scenes are still)",
                   "device_seed": "which device"}


# The TaskConfig fields that switch a part of the pipeline on, off or to another method
# (`russ-sim sweep --list`); any other field can be set or gridded as well.
ABLATION_SWITCHES = {
    "mask_backend": "arm mask for registration and the Dice trigger (learned UNet, colour/depth threshold, ground truth)",
    "oracle_transform": "the true phantom transform instead of the registration",
    "trigger_mode": "Dice trigger (Eq. 6): per slice with averaged masks, or the paper's whole-mask rule",
    "dice_threshold": "T_dice of Eq. 6",
    "dice_slice_threshold": "the trigger's slice score threshold (null: T_dice)",
    "dice_lag_frames": "j of Eq. 6 (camera frames between the compared masks)",
    "registration_frames": "depth frames averaged into the camera cloud P_c",
    "resume_without_marker": "resume after a move without the ArUco check of Eq. 7 when the marker is hidden",
    "resume_threshold_m": "e_mc below which the scan resumes (Eq. 7)",
    "confidence_correction": "in-plane probe correction from the confidence map (Eq. 4-5)",
    "correction_threshold_deg": "|theta_c| below which no correction is made",
    "n_update": "poses one correction is spread over (Eq. 5)",
    "fine_adjustment": "fine adjustment of the stitched sweeps (Eq. 8-9)",
    "depth_noise": "the depth camera's noise model (an error source)",
    "error_profile": "ideal or realistic: every sourced device error at once (docs/errors.md)",
    "depth_bias_mm": "the Kinect's systematic depth field, mm RMS at 1 m (an error source; null: the profile's)",
    "probe_calibration_mm": "the probe calibration's error, mm (an error source; null: the profile's)",
    "depth_incidence": "depth noise growing as 1 / cos(incidence angle) (an error source; null: the profile's)",
    "depth_flying_pixels": "share of depth-edge pixels kept at a mixed depth (an error source; null: the profile's)",
    "depth_multipath_mm": "multipath depth error at concave junctions, mm (an error source; null: the profile's)",
    "rgb_extrinsic_deg": "the colour-to-depth registration's rotation error, deg RMS (an error source; null: the profile's)",
    "rgb_exposure_ms": "the colour exposure, ms: a moving phantom blurs over it (an error source; null: the profile's)",
    "joint_offset_deg": "the robot's joint zero-offset errors, deg RMS (an error source; null: the profile's)",
    "link_length_mm": "the robot model's link frame errors, mm RMS per component (an error source; null: the profile's)",
    "torque_offset_nm": "the joint torque sensors' offsets, N·m RMS (an error source; null: the profile's)",
    "torque_noise_nm": "the joint torque sensors' noise, N·m std per read (an error source; null: the profile's)",
    "plan_tilt_error_deg": "an in-plane tilt error of every planned pose (an error source)",
    "sensor_latency_frames": "sensor frames observed one period after exposure",
    "move_kind": "what a move does: the board (rigid), the elbow (flexion), the forearm (rotation) or all (combined)",
    "motion_model": "the pipeline's arm after a move: one rigid body (the paper's) or two parts joined at the elbow",
}


def _spec(key: str, seed: int, **params) -> dict:
    return {"key": key, "seed": int(seed), "params": params}


# --- shared per-process state (a worker runs one experiment's episodes one after another) ---
_RIG = None


_HAND_EYE: dict = {}  # device errors → the pipeline's hand–eye estimate with that device


def _rig(seed: int, settings: dict | None = None):
    """The registration rig, built once per process; per-episode noise from `seed`; the
    camera device of the episode's error settings (DEVICE_SETTINGS)."""
    global _RIG
    from russ_sim.config import TaskConfig
    from russ_sim.episode import hand_eye
    from russ_sim.experiments.rig import Rig
    from russ_sim.sensors.errors import camera_errors

    device = camera_errors(TaskConfig(**{k: v for k, v in (settings or {}).items() if k in DEVICE_SETTINGS}))
    key = tuple(sorted(device.items()))
    if key not in _HAND_EYE:  # the pipeline's own calibration with this device, not the true pose
        _HAND_EYE[key] = hand_eye(0, True, **device)[0]
    if _RIG is None:
        _RIG = Rig(_HAND_EYE[key], seed=seed)
    _RIG.use_device(device, _HAND_EYE[key])
    _RIG.rng = np.random.default_rng(seed)
    return _RIG


def _pose_error(rig, T_est) -> dict:
    from russ_sim.experiments.rig import artery_error, rotation_deg
    from russ_sim.transforms import invert

    T_true = rig.T_base_phantom()
    E = invert(T_true) @ T_est
    mean, mx, _ = artery_error(T_est, T_true)
    return {"rot_err_deg": rotation_deg(E), "trans_err_mm": 1e3 * float(np.linalg.norm(E[:3, 3])),
            "artery_err_mean_mm": 1e3 * mean, "artery_err_max_mm": 1e3 * mx}


# --- segmentation (Table I) -------------------------------------------------------------
SEG_IMAGES = 25


def _seg_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"{v}-{i:03d}", SEED_BASE + 100 * k + i, variant=v, images=2 if tiny else SEG_IMAGES)
            for k, v in enumerate(("arm", "forearm")) for i in range(n)]


def _seg_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    from russ_sim.training.evaluate import evaluate_segmentation

    p = spec["params"]
    images = spec.get("settings", {}).get("images", p["images"])
    r = evaluate_segmentation(p["variant"], images, spec["seed"], ("learned", "threshold"), progress=False)
    return r, {"variant": p["variant"], "images": images, "frame_size": r["frame_size"], "torch_threads": 1}


# --- CT → camera ICP convergence ---------------------------------------------------------
def _icp_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"pose-{i:03d}", SEED_BASE + 300 + i) for i in range(n)]


def _icp_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    from russ_sim.registration import REGISTRATION_FRAMES, skin_template
    from russ_sim.registration.ct import CT_CONFIG, register_ct

    rig = _rig(spec["seed"], spec.get("settings"))
    move = rig.random_move(np.random.default_rng(spec["seed"]))
    frames = spec.get("settings", {}).get("registration_frames", REGISTRATION_FRAMES)
    cloud = rig.cloud(frames=frames)
    t0 = time.perf_counter()
    ct = register_ct(cloud)
    dt = time.perf_counter() - t0
    h = 1e3 * np.asarray(ct.result.rmse_history)
    out = {"move": {"dx_mm": 1e3 * move[0], "dy_mm": 1e3 * move[1], "yaw_deg": move[2]},
           "points_camera": len(cloud.points), "points_ct": len(skin_template().points),
           "success": bool(ct.result.success), "rmse_mm": 1e3 * float(ct.result.rmse), "fitness": float(ct.result.fitness),
           "icp_iterations": len(h), "rmse_history_mm": h.tolist(), "time_ms": 1e3 * dt, **_pose_error(rig, ct.T_base_ct)}
    return out, {"registration": _config_dict(CT_CONFIG), "mask": "ground-truth arm segmentation",
                 "depth_noise": True, "camera_errors": dict(rig._device), "registration_frames": frames}


def _config_dict(c) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(c).items()}


# --- ICP under occlusion (crops) ----------------------------------------------------------
def _crop_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"pose-{i:03d}", SEED_BASE + 400 + i) for i in range(n)]


def _crop_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    from russ_sim.registration import PAPER_CROPS, REGISTRATION_FRAMES, CameraCloud, crop_principal
    from russ_sim.registration.ct import crop_config, register_ct

    rig = _rig(spec["seed"], spec.get("settings"))
    rig.random_move(np.random.default_rng(spec["seed"]))
    frames = spec.get("settings", {}).get("registration_frames", REGISTRATION_FRAMES)
    cloud = rig.cloud(frames=frames)
    out = {}
    for name, keep in PAPER_CROPS.items():
        pts = crop_principal(cloud.points, keep)
        t0 = time.perf_counter()
        ct = register_ct(CameraCloud(pts, cloud.plane, cloud.n_bbox, cloud.viewpoint), config=crop_config())
        r = ct.result
        out[name] = {"points": len(pts), "success": bool(r.success), "rmse_mm": 1e3 * float(r.rmse),
                     "fitness": float(r.fitness), "failure": r.failure, "reason": r.reason,
                     "axis_margin": float(r.axis_margin) if np.isfinite(r.axis_margin) else None,
                     "icp_iterations": len(r.rmse_history), "time_ms": 1e3 * (time.perf_counter() - t0),
                     **_pose_error(rig, ct.T_base_ct)}
    return out, {"crops": {k: list(v) for k, v in PAPER_CROPS.items()}, "registration": _config_dict(crop_config()),
                 "mask": "ground-truth arm segmentation", "camera_errors": dict(rig._device), "registration_frames": frames}


# --- episodes of the env + policy -----------------------------------------------------------
def _env_run(name: str) -> Callable[[dict, bool], tuple[dict, dict]]:
    def run(spec: dict, tiny: bool) -> tuple[dict, dict]:
        task, overrides, until = EXPERIMENTS[name].task(spec, tiny)
        return _episode(spec["seed"], task, until=until, **overrides)
    return run


def _episode(seed: int, task: str, until=None, **overrides) -> tuple[dict, dict]:
    from russ_sim.episode import run_episode
    from russ_sim.config import load_task

    cfg = load_task(task, **overrides)
    s = run_episode(seed=seed, config=cfg, progress=False, record=False, until=until).summary
    return s, {"task": task, **_config_dict(cfg)}


# confidence correction: a static sweep with an in-plane tilt error in the plan (the
# situation Eq. 4–5 are for; scripts/ablation_confidence.py measured 95.6 % → 100 % at 22°)
CONFIDENCE_SETTINGS = {"moves": 0, "sweep_start_m": 0.05, "sweep_length_m": 0.12, "plan_tilt_error_deg": 22.0}


def _conf_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"seed-{i:03d}-{'on' if on else 'off'}", SEED_BASE + 500 + i, correction=on)
            for i in range(n) for on in (False, True)]


def _conf_task(spec: dict, tiny: bool):
    settings = dict(CONFIDENCE_SETTINGS, sweep_length_m=0.03 if tiny else CONFIDENCE_SETTINGS["sweep_length_m"])
    return "fast_scan", {**settings, **spec.get("settings", {}), "confidence_correction": spec["params"]["correction"]}, None


# motion compensation (e_mc): the episode ends once e_mc is measured — the rest of the
# sweep does not change it. The move comes early in the sweep to save time.
MOTION_SETTINGS = {"moves": 1, "move_window_s": (9.0, 14.0)}


def _motion_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"case{c}-{i:03d}", SEED_BASE + 600 + 100 * c + i, case=c) for c in (1, 2) for i in range(n)]


def _e_mc_measured(policy, env) -> bool:
    """The move's e_mc is in: an e_mc after the move began (not a false alarm's), or the sweep ended."""
    starts = [mv.start_s for mv in env._moves]
    return policy.failure is not None or any(e.kind == "e_mc" and starts and e.time > starts[0] for e in policy.events)


def _motion_task(spec: dict, tiny: bool):
    # tiny: the fast preset's sensor rates (lower than the paper's), an earlier move
    task = "fast_scan" if tiny else "motion_aware_scan"
    window = (7.5, 8.0) if tiny else MOTION_SETTINGS["move_window_s"]
    return task, {**MOTION_SETTINGS, "move_window_s": window, **spec.get("settings", {}),
                  "move_case": spec["params"]["case"]}, _e_mc_measured


# stitching: full sweeps with one move; gaps at the junction for the three methods
STITCH_SETTINGS = {"moves": 1, "sweep_start_m": 0.05, "sweep_length_m": 0.12, "move_window_s": (9.0, 12.0)}


def _stitch_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"seed-{i:03d}", SEED_BASE + 900 + i) for i in range(n)]


def _stitch_task(spec: dict, tiny: bool):
    settings = dict(STITCH_SETTINGS)
    if tiny:
        settings.update(sweep_length_m=0.05, move_window_s=(8.0, 8.5))
    return "fast_scan", {**settings, **spec.get("settings", {})}, None


# the articulated arm (beyond the paper): the elbow flexes (10–30°), the forearm turns
# (10–30°), or both with a move of the board, while the probe scans towards the elbow; the
# paper's rigid pipeline beside the part-wise one, on the same seeds (the same moves)
ARTICULATED_SETTINGS = {"moves": 1, "sweep_start_m": 0.18, "sweep_length_m": 0.10, "move_window_s": (10.0, 11.5),
                        "episode_s": 60.0}
ARTICULATED_KINDS = ("flexion", "rotation", "combined")
MOTION_MODELS_COMPARED = ("rigid", "parts")


def _art_episodes(n: int, tiny: bool) -> list[dict]:
    kinds = ARTICULATED_KINDS[:1] if tiny else ARTICULATED_KINDS  # tiny: flexion only
    return [_spec(f"{kind}-{model}-{i:03d}", SEED_BASE + 1200 + 100 * k + i, kind=kind, model=model)
            for k, kind in enumerate(kinds) for i in range(n) for model in MOTION_MODELS_COMPARED]


def _art_task(spec: dict, tiny: bool):
    settings = dict(ARTICULATED_SETTINGS)
    if tiny:
        settings.update(sweep_start_m=0.20, sweep_length_m=0.05, move_window_s=(8.6, 8.8))
    return "fast_scan", {**settings, **spec.get("settings", {}), "move_kind": spec["params"]["kind"],
                         "motion_model": spec["params"]["model"]}, None


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("segmentation", "Table I: arm / forearm segmentation, Dice and ms per image on held-out renders",
               "Dice 0.94 ± 0.04 (phantom, 633 images) / 0.95 ± 0.03 (forearm, 704); 5.3 / 5.4 ms on a GTX 1080",
               8, _seg_episodes, _seg_run, own=("images",)),
    Experiment("icp-convergence", "CT → camera registration: ICP residual per iteration over random phantom poses",
               "MSE converges to 0.2 mm after 25 iterations; final 0.16 mm (P_ct 1379 pts, P_c 925 pts)",
               10, _icp_episodes, _icp_run, own=("registration_frames", *DEVICE_SETTINGS)),
    Experiment("icp-crop", "ICP under occlusion: P_c cropped along its first principal axis",
               "10 / 20 / 40 % / 10+90 %: converged after 64, 68, 83, 168 iterations; final MSE 0.3, 1.6, 4.4, 2.7 mm; "
               "~336 ms per registration", 10, _crop_episodes, _crop_run,
               own=("registration_frames", *DEVICE_SETTINGS)),
    Experiment("confidence", "Confidence correction (Eq. 4–5) on vs off on the same tilted path",
               "without: artery partly out of view; with: complete", 4, _conf_episodes, _env_run("confidence"),
               task=_conf_task, fixed=("confidence_correction",)),
    Experiment("motion", "Motion compensation: e_mc after random moves, case 1 (robot away) and case 2 (in contact)",
               "e_mc 6.1 ± 1.6 mm (case 1) / 6.9 ± 1.6 mm (case 2), 20 moves each; both normal (Lilliefors); "
               "t-test p = 0.14", 20, _motion_episodes, _env_run("motion"),
               task=_motion_task, fixed=("move_case",)),
    Experiment("stitching", "Stitching the sweeps before and after a move: none / registration / + fine adjustment",
               "gap and dislocation at the junction removed only by the fine adjustment", 6,
               _stitch_episodes, _env_run("stitching"), task=_stitch_task),
    Experiment("articulated", "Articulated arm (beyond the paper): elbow flexion, forearm rotation and both with a "
               "board move; the rigid pipeline beside the part-wise one (artery TRE, coverage, junction gap, completion)",
               "not in the paper: it moves the phantom rigidly only", 10, _art_episodes, _env_run("articulated"),
               task=_art_task, fixed=("move_kind", "motion_model")),
)}
