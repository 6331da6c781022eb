"""One full episode: hand–eye calibration, the env, the MotionAwarePolicy, then metrics
against ground truth (summary.json keys of DESIGN.md), the stitched volume, plots and a
Rerun recording. The policy sees observations and the non-ground-truth part of `info`
only (the oracle ablations excepted); the metrics here read ground truth."""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from russ_sim.atomic import atomic_path, plain, write_json
from russ_sim.config import TaskConfig, load_task

# info keys that carry ground truth: hidden from the policy (tests check it never needs them)
GROUND_TRUTH_INFO = ("phantom_pose", "phantom_moving", "moves_applied", "contact_force", "vessel_in_view",
                     "vessel_mask", "coupled", "reward_terms", "marker_position", "arm_mask", "robot_mask")
JUNCTION_FRAMES = 10  # frames each side of a junction for the stitch gap


def policy_info(info: dict, config: TaskConfig) -> dict:
    """What the policy may read: sensor data; ground truth only for the oracle ablations."""
    keep = {k: v for k, v in info.items() if k not in GROUND_TRUTH_INFO}
    if config.mask_backend == "oracle":
        keep.update({k: info[k] for k in ("arm_mask", "robot_mask") if k in info})
    if config.oracle_transform:
        keep["phantom_pose"] = info["phantom_pose"]
    return keep


@lru_cache(maxsize=4)
def hand_eye(seed: int = 0, depth_noise: bool = True) -> tuple[np.ndarray, float, float]:
    """(T_base_camera estimate, fit residual m, true error m) from the chessboard
    calibration run in its own twin scene (russ_sim.registration.handeye)."""
    from russ_sim.registration import calibrate_in_twin

    result, T_true = calibrate_in_twin(seed=seed, depth_noise=depth_noise)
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
    T_base_camera, he_residual, he_error = hand_eye(0, config.depth_noise)
    env = ScanEnv(config=config)
    seg, vessel = _segmenters(config, env)
    policy = MotionAwarePolicy(config, env.camera_intrinsics, T_base_camera, seg, vessel, env.control_dt)
    obs, info = env.reset(seed=seed)
    wall_start = time.perf_counter()
    limit = min(config.episode_s, max_sim_s or np.inf)
    trace = {k: [] for k in ("time", "contact_force", "probe", "phantom", "marker", "force_cmd", "phase",
                              "vessel_in_view", "moving")}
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
            us_gt[policy.frames[-1].time] = (info["vessel_in_view"], info["phantom_pose"].copy())
        obs, _, terminated, truncated, info = env.step(action)
        if observe is not None:
            observe(obs, info)
        t = float(obs["time"][0])
        trace["time"].append(t)
        trace["contact_force"].append(info["contact_force"])
        trace["probe"].append(obs["probe_pose"][:3].copy())
        trace["phantom"].append(info["phantom_pose"].copy())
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
    summary = _summary(seed, config, env, policy, log, us_gt, sim_time, wall_loop, time.perf_counter() - wall0,
                       terminated)
    summary["compute_threads"] = threads
    summary["vessel_masks_wall_s"] = wall_vessel
    summary["hand_eye_residual_mm"] = 1e3 * he_residual
    summary["hand_eye_error_mm"] = 1e3 * he_error
    env.close()
    if out_dir is not None:
        write_outputs(Path(out_dir), summary, policy, log, record)
    return EpisodeResult(summary, policy, log)


def _true_centerline(pose7: np.ndarray, n: int = 4000) -> np.ndarray:
    from russ_sim.phantom import ArmPhantom
    from russ_sim.transforms import quat_to_mat

    ph = ArmPhantom()
    half = ph.params.artery_length / 2
    pts = ph.artery_centerline(np.linspace(-half, half, n))
    return pts @ quat_to_mat(pose7[3:]).T + pose7[:3]


def _phantom_x(point: np.ndarray, pose7: np.ndarray) -> float:
    from russ_sim.transforms import quat_to_mat

    return float(quat_to_mat(pose7[3:])[:, 0] @ (point - pose7[:3]))


def _summary(seed, config, env, policy, log, us_gt, sim_time, wall_loop, wall_total, terminated) -> dict:
    from russ_sim.compounding import STITCH_METHODS, junction_gap, offsets_from_centerline, vessel_points
    from russ_sim.transforms import invert

    moves = env.unwrapped._moves if hasattr(env, "unwrapped") else env._moves
    t = log["time"]
    applied = [mv for mv in moves if mv.start_s <= sim_time]
    detections = [e.time for e in policy.events if e.kind == "motion_detected"]
    delays, detected = [], 0
    for mv in applied:
        hits = [d for d in detections if mv.start_s <= d <= mv.start_s + config.move_min_gap_s]
        if hits:
            detected += 1
            delays.append(hits[0] - mv.start_s)
    false_stops = len(detections) - detected
    # e_mc per applied move: the first re-registration after the move began (a false
    # alarm's e_mc before it belongs to no move), from the detected and the true marker
    e_meas, e_true = [], []
    emc_events = [e for e in policy.events if e.kind == "e_mc"]  # one per T_mc, in order
    for mv in applied:
        k = next((k for k, ev in enumerate(emc_events) if ev.time > mv.start_s), None)
        if k is None or k >= len(policy.T_mc_list):
            continue
        T_mc = policy.T_mc_list[k]
        i0 = max(int(np.searchsorted(t, mv.start_s)) - 1, 0)
        i1 = min(int(np.searchsorted(t, emc_events[k].time)), len(t) - 1)
        p0, p1 = log["marker"][i0], log["marker"][i1]
        e_true.append(1e3 * float(np.linalg.norm(p1 - (T_mc[:3, :3] @ p0 + T_mc[:3, 3]))))
        e = policy.e_mc_list[k]
        e_meas.append(1e3 * e if np.isfinite(e) else None)
    # coverage of the planned artery length (phantom x, true pose at planning time)
    coverage = 0.0
    if policy.trajectory is not None and len(t):
        plan_pose = log["phantom"][0]
        traj0 = policy.trajectory.positions
        if policy.T_mc_list:  # the stored trajectory follows the phantom: bring it back to the first pose
            T_total = np.eye(4)
            for T_mc in policy.T_mc_list:
                T_total = T_mc @ T_total
            T_back = invert(T_total)
            traj0 = traj0 @ T_back[:3, :3].T + T_back[:3, 3]
        xs = np.array([_phantom_x(p, plan_pose) for p in (traj0[0], traj0[-1])])
        lo, hi = xs.min(), xs.max()
        bins = np.zeros(max(int(np.ceil((hi - lo) / 0.001)), 1), bool)
        for f in policy.frames:
            gt = us_gt.get(f.time)
            if gt is None or not gt[0]:
                continue
            x = _phantom_x(f.T_base_probe[:3, 3], gt[1])
            k = int((x - lo) / 0.001)
            if 0 <= k < len(bins):
                bins[k] = True
        coverage = float(bins.mean())
    # stitched geometry against the true artery (after the last move)
    final_line = _true_centerline(log["phantom"][-1]) if len(t) else None
    cents = [policy._centroid(f) for f in policy.frames]
    sweeps = np.array([f.sweep for f in policy.frames])
    gaps = {m: None for m in STITCH_METHODS}
    # The first move's junction: the last frames taken before it began and the first after
    # it ended, whichever sweeps they belong to (a false alarm may add an empty sweep).
    junction = None
    if applied and policy.frames:
        times = np.array([f.time for f in policy.frames])
        tail = np.nonzero(times < applied[0].start_s)[0][-JUNCTION_FRAMES:]
        head = np.nonzero(times > applied[0].end_s)[0][:JUNCTION_FRAMES]
        if len(tail) and len(head) and sweeps[head[0]] > sweeps[tail[-1]]:
            junction = (tail, head)
    centerline_err = None
    if policy.frames and final_line is not None:
        best = "fine" if config.fine_adjustment else "registration"
        for m in STITCH_METHODS:
            pts = vessel_points(policy.stitched_poses(m), cents)
            off = offsets_from_centerline(pts, final_line)
            if m == best:
                d = np.linalg.norm(off, axis=1)
                centerline_err = float(1e3 * np.nanmean(d)) if np.isfinite(d).any() else None
            if junction is not None:
                g = junction_gap(off[junction[0]], off[junction[1]])
                gaps[m] = None if not np.isfinite(g) else 1e3 * g
    scan = log["phase"] == "scan" if len(t) else np.zeros(0, bool)
    f_scan = log["contact_force"][scan] if scan.any() else np.zeros(1)
    return {
        "seed": int(seed),
        "task": config.name,
        "move_case": config.move_case,
        "moves_applied": len(applied),
        "moves_detected": detected,
        "false_stops": false_stops,
        "detection_delay_s": delays,
        "e_mc_mm": e_meas,
        "e_mc_true_mm": e_true,
        "resumed": list(policy.resumed),
        "sweep_complete": bool(policy.sweep_complete),
        "failure": policy.failure,
        "coverage": coverage,
        "centerline_error_mm": centerline_err,
        "stitch_gap_mm": gaps,
        "confidence_corrections": policy.corrections,
        "vessel_in_view_fraction": float(log["vessel_in_view"][scan].mean()) if scan.any() else 0.0,
        "force_mean_N": float(f_scan.mean()),
        "force_std_N": float(f_scan.std()),
        "force_max_N": float(log["contact_force"].max()) if len(t) else 0.0,
        "safety_stop": bool(terminated),
        "frames_tracked": len(policy.frames),
        "sim_time_s": sim_time,
        "wall_time_s": wall_total,
        "real_time_factor": sim_time / wall_loop if wall_loop > 0 else None,
        "events": [{"t": round(e.time, 3), "kind": e.kind, **{k: plain(v) for k, v in e.detail.items()}}
                   for e in policy.events],
    }


def write_outputs(out: Path, summary: dict, policy, log: dict, record: bool = True) -> None:
    """summary.json, volume.nrrd (+ _vessel), episode.png (path, force, Dice, events) and
    episode.rrd (Rerun) into `out`; every file written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    if policy.frames:
        from russ_sim.compounding import compound, write_nrrd
        from russ_sim.transforms import invert

        method = "fine" if policy.config.fine_adjustment else "registration"
        poses = policy.stitched_poses(method)
        frames = [f._replace(T_base_probe=T) for f, T in zip(policy.frames, poses)]
        T_vol = invert(policy.T_base_ct) if policy.T_base_ct is not None else np.eye(4)
        write_nrrd(compound(frames, T_vol, spacing=0.0005), out / "volume.nrrd")
    _plot(out / "episode.png", summary, policy, log)
    if record:
        _record(out / "episode.rrd", policy, log)
    write_json(out / "summary.json", summary)


def _plot(path: Path, summary, policy, log) -> None:
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend is left alone

    fig = Figure(figsize=(11, 7))
    ax = fig.subplots(2, 2)
    t = log["time"]
    if len(t):
        ax[0, 0].plot(log["probe"][:, 1] * 1e3, log["probe"][:, 0] * 1e3, lw=0.8, label="probe")
        if policy.trajectory is not None:
            p = policy.trajectory.positions
            ax[0, 0].plot(p[:, 1] * 1e3, p[:, 0] * 1e3, "--", lw=0.8, label="plan (last)")
        ax[0, 0].set(xlabel="y_b (mm)", ylabel="x_b (mm)", title="probe path (top view)")
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].plot(t, log["contact_force"], lw=0.6, label="contact (MuJoCo)")
        ax[0, 1].plot(t, log["force_cmd"], lw=0.6, label="desired")
        ax[0, 1].set(xlabel="sim time (s)", ylabel="N", title="contact force")
        ax[0, 1].legend(fontsize=8)
    if policy.dice_log:
        d = np.array(policy.dice_log)
        ax[1, 0].plot(d[:, 0], d[:, 1], ".", ms=2)
        ax[1, 0].axhline(policy.config.dice_threshold, color="r", lw=0.8)
    ax[1, 0].set(xlabel="sim time (s)", ylabel="Dice (Eq. 6)", title="motion monitor", ylim=(0.8, 1.01))
    for k, e in enumerate(policy.events):
        ax[1, 1].plot([e.time], [k], "o", ms=3)
        ax[1, 1].text(e.time, k, " " + e.kind, fontsize=6, va="center")
    ax[1, 1].set(xlabel="sim time (s)", title="events", yticks=[])
    fig.suptitle(f"seed {summary['seed']}: coverage {summary['coverage']:.2f}, moves {summary['moves_applied']}, "
                 f"detected {summary['moves_detected']}, RTF {summary['real_time_factor'] or 0:.2f}")
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _record(path: Path, policy, log) -> None:
    import rerun as rr

    with atomic_path(path, ".rrd") as tmp:
        rec = rr.RecordingStream(application_id="russ_sim")
        rec.save(str(tmp))
        if policy.trajectory is not None:
            rec.log("world/plan", rr.LineStrips3D([policy.trajectory.positions]), static=True)
        if len(log["time"]):
            rec.log("world/probe_path", rr.LineStrips3D([log["probe"]]), static=True)
        for f in policy.frames[::5]:
            rec.set_time("sim_time", duration=f.time)
            rec.log("us/bmode", rr.Image(f.image))
            rec.log("world/probe", rr.Points3D([f.T_base_probe[:3, 3]], radii=0.002))
        for k in range(0, len(log["time"]), 10):
            rec.set_time("sim_time", duration=float(log["time"][k]))
            rec.log("plots/contact_force", rr.Scalars(float(log["contact_force"][k])))
        for e in policy.events:
            rec.set_time("sim_time", duration=e.time)
            rec.log("events", rr.TextLog(e.kind))
        rec.flush()
        del rec


def print_summary(s: dict) -> None:
    """The short human summary the main job prints."""
    def mm(v):
        return "—" if v is None else f"{v:.1f} mm"

    g = s["stitch_gap_mm"]
    rows = [
        ("phantom moves applied / detected", f"{s['moves_applied']} / {s['moves_detected']}"
         + (f"  (false stops {s['false_stops']})" if s["false_stops"] else "")),
        ("detection delay", ", ".join(f"{d:.2f} s" for d in s["detection_delay_s"]) or "—"),
        ("e_mc from the marker / with true marker poses",
         f"{', '.join(mm(e) for e in s['e_mc_mm']) or '—'} / {', '.join(mm(e) for e in s['e_mc_true_mm']) or '—'}"),
        ("resumed at the break point", ", ".join(str(r) for r in s["resumed"]) or "—"),
        ("sweep complete", str(s["sweep_complete"]) + (f" ({s['failure']})" if s.get("failure") else "")),
        ("coverage of the planned artery", f"{100 * s['coverage']:.1f} %"),
        ("vessel centerline error", mm(s["centerline_error_mm"])),
        ("stitch gap none / registration / fine", f"{mm(g['none'])} / {mm(g['registration'])} / {mm(g['fine'])}"),
        ("confidence corrections", str(s["confidence_corrections"])),
        ("contact force while scanning", f"{s['force_mean_N']:.2f} ± {s['force_std_N']:.2f} N (max {s['force_max_N']:.2f} N)"),
        ("hand–eye residual / true error", f"{s['hand_eye_residual_mm']:.2f} / {s['hand_eye_error_mm']:.2f} mm"),
        ("sim time / wall time", f"{s['sim_time_s']:.1f} s / {s['wall_time_s']:.1f} s"),
        ("real-time factor (episode loop)", f"{s['real_time_factor']:.2f}x on {s['compute_threads']} thread(s)"),
        ("vessel masks of the tracked frames (after the loop)", f"{s['vessel_masks_wall_s']:.1f} s"),
    ]
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
