"""The episode's summary metrics (summary.json keys), from the policy's events and frames
and the ground-truth traces run_episode logs: moves detected and their delays, e_mc,
coverage of the planned artery, centerline error and stitch gaps, contact force."""

from __future__ import annotations

import numpy as np

from russ_sim.atomic import plain

JUNCTION_FRAMES = 10  # frames each side of a junction for the stitch gap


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


def episode_summary(seed, config, env, policy, log, us_gt, sim_time, wall_loop, wall_total, terminated) -> dict:
    """summary.json of one episode (everything but the fields run_episode adds: threads, hand–eye)."""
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
