"""Component timings of the pipeline (`russ-sim bench`): ms per call, median of repeated
calls after a warm-up, on the machine and settings reported with them."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from russ_sim.atomic import write_json


def _median_ms(fn, repeats: int) -> float:
    fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t) * 1e3)


def _paired_ms(fa, fb, repeats: int) -> tuple[float, float]:
    """Medians (ms) of two functions timed in alternation, so a change of the machine's load
    during the measurement weighs on both alike (their ratio is what the budget uses)."""
    fa(), fb()
    ta, tb = [], []
    for _ in range(repeats):
        for fn, t in ((fa, ta), (fb, tb)):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    return float(np.median(ta) * 1e3), float(np.median(tb) * 1e3)


def component_timings(repeats: int = 10) -> dict:
    from russ_sim.episode import hand_eye
    from russ_sim.transforms import quat_to_rotvec
    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.perception import load_arm_segmenter, load_vessel_segmenter
    from russ_sim.registration import camera_cloud, reregister
    from russ_sim.registration.ct import register_ct
    from russ_sim.sensors.confidence import confidence_map

    from russ_sim.threads import set_compute_threads

    set_compute_threads(1)  # per-component figures are one core's
    env = ScanEnv("static_scan")
    obs, _ = env.reset(seed=0)
    m, d = env.model, env.data
    out: dict[str, float] = {}
    pose = obs["probe_pose"]
    hold = np.concatenate([pose[:3], quat_to_rotvec(pose[3:]), [0.0]])
    out["env_step_no_render_ms"] = _median_ms(lambda: env.loop.step(env._target_from_action(hold), 1), repeats * 10)
    # the same control period of bare physics: mj_step × decimation, no law, no estimate
    import mujoco

    n_sub = env.loop.decimation

    def raw_period():
        for _ in range(n_sub):
            mujoco.mj_step(m, d)

    snapshot = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.time)
    out["raw_mj_step_period_ms"] = _median_ms(raw_period, repeats * 10)
    d.qpos[:], d.qvel[:], d.act[:], d.time = snapshot
    mujoco.mj_forward(m, d)
    out["control_overhead_ratio"] = out["env_step_no_render_ms"] / out["raw_mj_step_period_ms"]
    out["camera_rgbd_512x384_ms"] = _median_ms(lambda: env.camera.capture(d, np.random.default_rng(0)), repeats)
    from russ_sim.sensors import CameraConfig, RGBDCamera

    single = RGBDCamera(m, CameraConfig(layered=False))  # the baseline: one pass of the whole scene
    out["camera_rgbd_single_pass_ms"] = _median_ms(lambda: single.capture(d, np.random.default_rng(0)), repeats)
    single.close()
    out["camera_layered_vs_single_pass_ratio"] = out["camera_rgbd_512x384_ms"] / out["camera_rgbd_single_pass_ms"]
    # the realistic error profile's camera (the device's systematic depth field) against the ideal one
    from russ_sim.config import load_task
    from russ_sim.sensors.errors import camera_errors

    real = RGBDCamera(m, CameraConfig(**camera_errors(load_task("static_scan", error_profile="realistic"))))
    ideal_ms, out["camera_rgbd_realistic_ms"] = _paired_ms(lambda: env.camera.capture(d, np.random.default_rng(0)),
                                                           lambda: real.capture(d, np.random.default_rng(0)), repeats)
    real.close()
    out["camera_realistic_vs_ideal_ratio"] = out["camera_rgbd_realistic_ms"] / ideal_ms
    out["camera_still_1536x1152_ms"] = _median_ms(lambda: env.still_camera.capture(d, np.random.default_rng(0)), max(3, repeats // 3))
    real_still = RGBDCamera(m, CameraConfig(width=1536, height=1152,
                                            **camera_errors(load_task("static_scan", error_profile="realistic"))))
    still_ms, out["camera_still_realistic_ms"] = _paired_ms(
        lambda: env.still_camera.capture(d, np.random.default_rng(0)),
        lambda: real_still.capture(d, np.random.default_rng(0)), max(3, repeats // 3))
    out["camera_still_realistic_vs_ideal_ratio"] = out["camera_still_realistic_ms"] / still_ms
    real_still.close()
    frame = env.camera.capture(d, np.random.default_rng(0))
    # B-mode with the probe on the arm (placed kinematically above the artery is enough for timing)
    from russ_sim.control.scenarios import approach
    from russ_sim.phantom.pose import phantom_pose, skin_point
    from russ_sim.planning.orientation import probe_down_quat
    from russ_sim.phantom import ArmPhantom

    R, p = phantom_pose(m, d)
    ph = ArmPhantom()
    centre = ph.artery_centerline(np.array([-0.12]))[0]
    on_skin = skin_point(ph, R, p, -0.12, centre[1])
    approach(env.loop, on_skin, probe_down_quat(R), 5.0)
    # a control period while scanning: the law and 10 physics steps with the probe pressed
    # on the arm (contacts with the skin), as the loop spends it
    from russ_sim.control import Target

    pressed = Target(on_skin, probe_down_quat(R), 5.0)
    out["control_step_in_contact_ms"] = _median_ms(lambda: env.loop.step(pressed, 1), repeats * 10)
    # the same period with the realistic robot: torque-sensor errors, the wrench estimate on the
    # robot's own Jacobian, and its own kinematics for the target and the reported pose
    real_env = ScanEnv("static_scan", error_profile="realistic", observe_rgb=False, observe_depth=False,
                       observe_bmode=False, still_every_s=0.0)
    real_env.reset(seed=0)
    approach(real_env.loop, on_skin, probe_down_quat(R), 5.0)

    errors = (real_env.loop.torque_sensor_error, real_env.loop.wrench_kinematics)

    def step(with_errors: bool):  # the same env and state, the robot's error model on or off
        real_env.loop.torque_sensor_error, real_env.loop.wrench_kinematics = errors if with_errors else (None, None)
        real_env.loop.step(real_env._true_target(pressed) if with_errors else pressed, 1)
        return real_env.probe_pose() if with_errors else real_env.true_probe_pose()

    ideal_step_ms, out["control_step_in_contact_realistic_ms"] = _paired_ms(lambda: step(False), lambda: step(True),
                                                                           repeats * 10)
    out["control_realistic_vs_ideal_ratio"] = out["control_step_in_contact_realistic_ms"] / ideal_step_ms
    real_env.close()
    bmode = env.ultrasound.render(d).image
    out["bmode_ms"] = _median_ms(lambda: env.ultrasound.render(d), repeats)
    out["confidence_fast_ms"] = _median_ms(lambda: confidence_map(bmode), max(3, repeats // 3))
    out["confidence_exact_ms"] = _median_ms(lambda: confidence_map(bmode, method="exact"), 3)
    seg = load_arm_segmenter()
    vessel = load_vessel_segmenter()
    # as the scan loop calls them: arm + robot masks (Eq. 6 with occlusion), the vessel
    # mask on the tracked frame's pixel grid
    from russ_sim.config import load_task
    from russ_sim.perception import MotionTrigger
    from russ_sim.policy.motion_aware import FRAME_STRIDE, trigger_config

    out["arm_segmentation_ms"] = _median_ms(lambda: seg.masks(frame.rgb), repeats)
    out["vessel_segmentation_ms"] = _median_ms(lambda: vessel.mask(bmode, FRAME_STRIDE), repeats)
    # as the policy makes them after the scan (finish_frames): batched, per frame
    eight = [bmode] * 8
    out["vessel_segmentation_batched_ms"] = _median_ms(lambda: vessel.masks(eight, FRAME_STRIDE), max(3, repeats // 3)) / 8
    masks = seg.masks(frame.rgb)
    tc = trigger_config(load_task("motion_aware_scan"), env.control_dt)
    trigger = MotionTrigger(seg, tc)
    for _ in range(tc.lag_frames + tc.average_frames):  # a full history: every call scores
        trigger.update_masks(*masks)
    out["motion_trigger_update_ms"] = _median_ms(lambda: trigger.update_masks(*masks), repeats)
    T_base_camera = hand_eye()[0]
    reset = ScanEnv("static_scan")  # robot parked: the arm seen whole, as the policy registers it
    o2, _ = reset.reset(seed=0)
    arm2 = load_arm_segmenter()(o2["rgb"])
    out["camera_cloud_ms"] = _median_ms(lambda: camera_cloud(o2["depth"], reset.camera_intrinsics, arm2, T_base_camera), repeats)
    cloud = camera_cloud(o2["depth"], reset.camera_intrinsics, arm2, T_base_camera)
    out["ct_registration_ms"] = _median_ms(lambda: register_ct(cloud), 2)
    ct = register_ct(cloud)
    out["reregistration_ms"] = _median_ms(lambda: reregister(cloud, ct.T_base_ct), max(3, repeats // 2))
    reset.close()
    env.close()
    out["confidence_fast_vs_exact_speedup"] = out["confidence_exact_ms"] / out["confidence_fast_ms"]
    return out


def episode_real_time_factor(task: str = "motion_aware_scan", sim_s: float = 20.0, seed: int = 0,
                             threads: int | None = None, sensors: str = "process", **settings) -> dict:
    """The first `sim_s` of the main job's episode (hand–eye, registration, approach and
    scanning at the task's sensor rates): simulated seconds per wall second of the loop.
    sensors: "process" (the main job's default: frames one period late, rendered in a
    second process, one thread per library in each) or "inline" (rendered in this
    process on `threads` cores, default all). settings: TaskConfig overrides."""
    from russ_sim.episode import run_episode
    from russ_sim.config import load_task
    from russ_sim.threads import cpu_count

    if sensors not in ("process", "inline"):
        raise ValueError(f"sensors must be 'process' or 'inline', got {sensors!r}")
    overrides = dict(sensor_latency_frames=1, sensor_process=True) if sensors == "process" else {}
    overrides.update(settings)
    threads = (1 if sensors == "process" else cpu_count()) if threads is None else threads
    s = run_episode(seed=seed, config=load_task(task, **overrides), progress=False, record=False, max_sim_s=sim_s,
                    threads=threads).summary
    return {"task": task, "sim_s": s["sim_time_s"], "real_time_factor": s["real_time_factor"], "threads": threads,
            "sensors": sensors, **({"settings": settings} if settings else {})}


# the main job's first 40 s hold its move (seed 0: at 24.2 s) and the re-registration: the
# articulated arm's episode bends the elbow where the rigid one moves the board, on the same
# seed and times, both with the part-wise pipeline (the scene's cost, not the pipeline's)
ARTICULATED_BENCH = {"move_kind": "flexion", "motion_model": "parts"}
RIGID_BENCH = {"move_kind": "rigid", "motion_model": "parts"}


def _warm_bent_kernels() -> None:
    """One B-mode frame and one heightfield cut of a bent arm (their numba kernels)."""
    import mujoco

    from russ_sim.phantom.articulation import Articulation
    from russ_sim.scene import SceneConfig, build_model, reset_to_home
    from russ_sim.scene.articulated import ArmJoint, CutHeightfields, forearm_mocap_pose
    from russ_sim.sensors.ultrasound import UltrasoundProbe

    m = build_model(SceneConfig(articulated=True))
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    d.mocap_pos[1], d.mocap_quat[1] = forearm_mocap_pose(d.mocap_pos[0], d.mocap_quat[0],
                                                         ArmJoint().forearm_transform(Articulation(20.0, 10.0)))
    mujoco.mj_forward(m, d)
    CutHeightfields(m).update(d)
    UltrasoundProbe(m).render(d)


def articulated_vs_rigid(sim_s: float = 40.0, pairs: int = 2) -> dict:
    """The main job's episode in the articulated scene against the rigid one: real-time
    factors of `pairs` episodes each, run in alternation (a load change weighs on both),
    and the ratio of their medians (articulated / rigid)."""
    # untimed: the bent arm's kernel specialisations compiled (or loaded from numba's disk
    # cache) here first, so no episode below pays for it
    episode_real_time_factor(sim_s=1.0, **ARTICULATED_BENCH)
    _warm_bent_kernels()
    rigid, bent = [], []
    for _ in range(pairs):
        rigid.append(episode_real_time_factor(sim_s=sim_s, **RIGID_BENCH)["real_time_factor"])
        bent.append(episode_real_time_factor(sim_s=sim_s, **ARTICULATED_BENCH)["real_time_factor"])
    return {"sim_s": sim_s, "settings": ARTICULATED_BENCH, "rigid_settings": RIGID_BENCH, "rigid": rigid, "articulated": bent,
            "ratio": float(np.median(bent) / np.median(rigid))}


def rate_budget(timings: dict, task: str = "motion_aware_scan") -> dict:
    """CPU seconds each component costs per simulated second at the task's rates (the
    component medians × how often the scan runs them), and the real-time factor they
    allow on one core and, perfectly split, on all cores. What the ≥ 1× goal is up against."""
    from russ_sim.config import load_task
    from russ_sim.policy.motion_aware import FRAME_STEP_M

    c = load_task(task)
    cam_hz, us_hz = c.control_hz / c.camera_every, c.control_hz / c.ultrasound_every
    per_s = {
        "physics_and_control": c.control_hz * timings["control_step_in_contact_ms"],
        "camera_rgbd": cam_hz * timings["camera_rgbd_512x384_ms"],
        "bmode": us_hz * timings["bmode_ms"],
        "still_camera": timings["camera_still_1536x1152_ms"] / c.still_every_s if c.still_every_s else 0.0,
        "arm_segmentation": cam_hz * timings["arm_segmentation_ms"],  # Eq. 6 on every frame while scanning
        "motion_trigger": cam_hz * timings["motion_trigger_update_ms"],
        "confidence_map": timings["confidence_fast_ms"] / c.confidence_every_s,
    }
    per_s = {k: v / 1e3 for k, v in per_s.items()}
    total = sum(per_s.values())
    # the realistic error profile: its cameras and its robot (own kinematics, torque sensors),
    # each by its ratio to the ideal one timed in alternation with it
    real = dict(per_s, camera_rgbd=per_s["camera_rgbd"] * timings["camera_realistic_vs_ideal_ratio"],
                physics_and_control=per_s["physics_and_control"] * timings["control_realistic_vs_ideal_ratio"],
                still_camera=per_s["still_camera"] * timings["camera_still_realistic_vs_ideal_ratio"])
    cores = os.cpu_count() or 1
    # not in the loop: the tracked frames' vessel masks, made after the scan (finish_frames)
    after = {"vessel_segmentation": c.scan_speed_m_s / FRAME_STEP_M * timings["vessel_segmentation_batched_ms"] / 1e3}
    return {"task": task, "rates_hz": {"control": c.control_hz, "camera": cam_hz, "ultrasound": us_hz},
            "cpu_s_per_sim_s": per_s, "total_cpu_s_per_sim_s": total, "after_loop_cpu_s_per_sim_s": after,
            "total_cpu_s_per_sim_s_realistic": sum(real.values()),
            "realistic_vs_ideal_cpu_ratio": sum(real.values()) / total,
            "rtf_bound_one_core": 1.0 / total, "rtf_bound_all_cores": cores / total, "cores": cores}


def _quat_to_mat(q):
    from russ_sim.transforms import quat_to_mat as _mat

    return _mat(q)


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform reports."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def write_bench(path: Path, repeats: int = 10, episode_s: float = 20.0) -> dict:
    import mujoco
    import torch

    from russ_sim.perception.precision import inference_dtype

    t = component_timings(repeats)
    report = {
        "timings_ms_median": t,
        # the main job's way, and inline rendering as the baseline of the same run
        "episode": episode_real_time_factor(sim_s=episode_s) if episode_s > 0 else None,
        "episode_inline": episode_real_time_factor(sim_s=episode_s, sensors="inline") if episode_s > 0 else None,
        "episode_articulated": articulated_vs_rigid() if episode_s > 0 else None,
        "scan_budget": rate_budget(t),
        "settings": {"repeats": repeats, "torch_threads": 1, "numba_threads": 1, "camera": "512x384", "bmode": "375x550",
                     "inference": str(inference_dtype()).removeprefix("torch."),
                     "confidence_tol": __import__("russ_sim.sensors.confidence", fromlist=["TOL"]).TOL},
        "machine": {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "mujoco": mujoco.__version__, "torch": torch.__version__,
                    "load_average_1min": os.getloadavg()[0]},
    }
    write_json(Path(path), report)
    return report
