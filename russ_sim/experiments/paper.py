"""The paper's Sec. IV experiments as sweeps: how each is split into episodes, what one
episode runs, and (in report.py) how the results are tabulated against the paper.

Every episode is a pure function of (experiment, seed, params, tiny): the same seeds
give the same results on the local pool and on Ray. Ground truth is read for the
metrics only; the pipeline under test (policy, registration, segmenter) never sees it.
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


def _spec(key: str, seed: int, **params) -> dict:
    return {"key": key, "seed": int(seed), "params": params}


# --- shared per-process state (a worker runs one experiment's episodes one after another) ---
_RIG = None


def _rig(seed: int):
    """The registration rig, built once per process; per-episode noise from `seed`."""
    global _RIG
    from russ_sim.episode import hand_eye
    from russ_sim.experiments.rig import Rig

    if _RIG is None:
        T_base_camera = hand_eye(0)[0]  # the pipeline's own calibration, not the true pose
        _RIG = Rig(T_base_camera, seed=seed)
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
    r = evaluate_segmentation(p["variant"], p["images"], spec["seed"], ("learned", "threshold"), progress=False)
    return r, {"variant": p["variant"], "images": p["images"], "frame_size": r["frame_size"], "torch_threads": 1}


# --- CT → camera ICP convergence ---------------------------------------------------------
def _icp_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"pose-{i:03d}", SEED_BASE + 300 + i) for i in range(n)]


def _icp_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    from russ_sim.registration import skin_template
    from russ_sim.registration.ct import CT_CONFIG, register_ct

    rig = _rig(spec["seed"])
    move = rig.random_move(np.random.default_rng(spec["seed"]))
    cloud = rig.cloud()
    t0 = time.perf_counter()
    ct = register_ct(cloud)
    dt = time.perf_counter() - t0
    h = 1e3 * np.asarray(ct.result.rmse_history)
    out = {"move": {"dx_mm": 1e3 * move[0], "dy_mm": 1e3 * move[1], "yaw_deg": move[2]},
           "points_camera": len(cloud.points), "points_ct": len(skin_template().points),
           "success": bool(ct.result.success), "rmse_mm": 1e3 * float(ct.result.rmse), "fitness": float(ct.result.fitness),
           "icp_iterations": len(h), "rmse_history_mm": h.tolist(), "time_ms": 1e3 * dt, **_pose_error(rig, ct.T_base_ct)}
    return out, {"registration": _config_dict(CT_CONFIG), "mask": "ground-truth arm segmentation",
                 "depth_noise": True}


def _config_dict(c) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(c).items()}


# --- ICP under occlusion (crops) ----------------------------------------------------------
def _crop_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"pose-{i:03d}", SEED_BASE + 400 + i) for i in range(n)]


def _crop_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    from russ_sim.registration import PAPER_CROPS, CameraCloud, crop_principal
    from russ_sim.registration.ct import crop_config, register_ct

    rig = _rig(spec["seed"])
    rig.random_move(np.random.default_rng(spec["seed"]))
    cloud = rig.cloud()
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
                 "mask": "ground-truth arm segmentation"}


# --- episodes of the env + policy -----------------------------------------------------------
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


def _conf_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    settings = dict(CONFIDENCE_SETTINGS, sweep_length_m=0.03 if tiny else CONFIDENCE_SETTINGS["sweep_length_m"])
    return _episode(spec["seed"], "fast_scan", confidence_correction=spec["params"]["correction"], **settings)


# motion compensation (e_mc): the episode ends once e_mc is measured — the rest of the
# sweep does not change it. The move comes early in the sweep to save time.
MOTION_SETTINGS = {"moves": 1, "move_window_s": (9.0, 14.0)}


def _motion_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"case{c}-{i:03d}", SEED_BASE + 600 + 100 * c + i, case=c) for c in (1, 2) for i in range(n)]


def _e_mc_measured(policy, env) -> bool:
    """The move's e_mc is in: an e_mc after the move began (not a false alarm's), or the sweep ended."""
    starts = [mv.start_s for mv in env._moves]
    return policy.failure is not None or any(e.kind == "e_mc" and starts and e.time > starts[0] for e in policy.events)


def _motion_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    # tiny: the fast preset's sensor rates (lower than the paper's), an earlier move
    task = "fast_scan" if tiny else "motion_aware_scan"
    window = (7.5, 8.0) if tiny else MOTION_SETTINGS["move_window_s"]
    s, cfg = _episode(spec["seed"], task, until=_e_mc_measured, moves=1, move_window_s=window,
                      move_case=spec["params"]["case"])
    return s, cfg


# stitching: full sweeps with one move; gaps at the junction for the three methods
STITCH_SETTINGS = {"moves": 1, "sweep_start_m": 0.05, "sweep_length_m": 0.12, "move_window_s": (9.0, 12.0)}


def _stitch_episodes(n: int, tiny: bool) -> list[dict]:
    return [_spec(f"seed-{i:03d}", SEED_BASE + 900 + i) for i in range(n)]


def _stitch_run(spec: dict, tiny: bool) -> tuple[dict, dict]:
    settings = dict(STITCH_SETTINGS)
    if tiny:
        settings.update(sweep_length_m=0.05, move_window_s=(8.0, 8.5))
    return _episode(spec["seed"], "fast_scan", **settings)


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("segmentation", "Table I: arm / forearm segmentation, Dice and ms per image on held-out renders",
               "Dice 0.94 ± 0.04 (phantom, 633 images) / 0.95 ± 0.03 (forearm, 704); 5.3 / 5.4 ms on a GTX 1080",
               8, _seg_episodes, _seg_run),
    Experiment("icp-convergence", "CT → camera registration: ICP residual per iteration over random phantom poses",
               "MSE converges to 0.2 mm after 25 iterations; final 0.16 mm (P_ct 1379 pts, P_c 925 pts)",
               10, _icp_episodes, _icp_run),
    Experiment("icp-crop", "ICP under occlusion: P_c cropped along its first principal axis",
               "10 / 20 / 40 % / 10+90 %: converged after 64, 68, 83, 168 iterations; final MSE 0.3, 1.6, 4.4, 2.7 mm; "
               "~336 ms per registration", 10, _crop_episodes, _crop_run),
    Experiment("confidence", "Confidence correction (Eq. 4–5) on vs off on the same tilted path",
               "without: artery partly out of view; with: complete", 4, _conf_episodes, _conf_run),
    Experiment("motion", "Motion compensation: e_mc after random moves, case 1 (robot away) and case 2 (in contact)",
               "e_mc 6.1 ± 1.6 mm (case 1) / 6.9 ± 1.6 mm (case 2), 20 moves each; both normal (Lilliefors); "
               "t-test p = 0.14", 20, _motion_episodes, _motion_run),
    Experiment("stitching", "Stitching the sweeps before and after a move: none / registration / + fine adjustment",
               "gap and dislocation at the junction removed only by the fine adjustment", 6,
               _stitch_episodes, _stitch_run),
)}
