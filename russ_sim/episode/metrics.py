"""The episode's summary metrics (summary.json keys), from the policy's events and frames
and the ground-truth traces run_episode logs: moves detected and their delays, e_mc,
coverage of the planned artery, centerline error and stitch gaps, contact force."""

from __future__ import annotations

import numpy as np

from russ_sim.atomic import plain

JUNCTION_FRAMES = 10  # frames each side of a junction for the stitch gap


def _true_map(pose7: np.ndarray, bend_deg=None):
    """Rest phantom points (N, 3) → their true positions in {b}: bent by the articulation
    (flexion, rotation in degrees; None or zeros: rest), then placed by the phantom's pose."""
    from russ_sim.phantom import ArmPhantom
    from russ_sim.phantom.articulation import Articulation, Elbow
    from russ_sim.transforms import quat_to_mat

    R, t = quat_to_mat(pose7[3:]), pose7[:3]
    if bend_deg is None or not np.any(bend_deg):
        return lambda p: np.asarray(p) @ R.T + t
    elbow, art = Elbow(ArmPhantom()), Articulation(*map(float, bend_deg))
    return lambda p: elbow.articulate(np.asarray(p), art) @ R.T + t


def _true_centerline(pose7: np.ndarray, bend_deg=None, n: int = 4000) -> np.ndarray:
    from russ_sim.phantom import ArmPhantom

    ph = ArmPhantom()
    half = ph.params.artery_length / 2
    return _true_map(pose7, bend_deg)(ph.artery_centerline(np.linspace(-half, half, n)))


def _phantom_x(point: np.ndarray, pose7: np.ndarray, bend_deg=None) -> float:
    """The rest arm's station (phantom x) of a point in {b}, for the phantom's true pose
    and articulation."""
    from russ_sim.transforms import quat_to_mat

    p = quat_to_mat(pose7[3:]).T @ (point - pose7[:3])
    if bend_deg is not None and np.any(bend_deg):
        from russ_sim.phantom import ArmPhantom
        from russ_sim.phantom.articulation import Articulation, Elbow

        p = Elbow(ArmPhantom()).rest(p[None, :], Articulation(*map(float, bend_deg)))[0]
    return float(p[0])


TRE_STEP_M = 0.001  # artery stations 1 mm apart along the remaining path


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rigid 4×4 minimising Σ|T·a − b|² (Kabsch: SVD of the cross-covariance)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = cb - T[:3, :3] @ ca
    return T


def path_tre(policy, log, config, applied) -> list[dict | None]:
    """Per applied move: the target registration error (mm) of the artery along the path
    left after the break — the last re-registration estimate after the move (taken or
    not: `accepted` says which) against the truth at that time — mean and max over its
    stations, and the mean on each part (the rest arm's station against the elbow; None
    where the remaining path has no station; all None where the registration found no
    pose at all). A move the trigger missed (`detected`
    False) is scored by the belief the scan went on with, from the first frame after the
    move began, against the truth once it ended. None where neither applies."""
    from russ_sim.phantom import ArmPhantom
    from russ_sim.registration import skin_template

    ph = ArmPhantom()
    t = log["time"]
    out = []
    detections = [e for e in policy.events if e.kind == "motion_detected"]
    for k, mv in enumerate(applied):
        until = applied[k + 1].start_s if k + 1 < len(applied) else np.inf
        regs = [r for r in policy.reregistrations if mv.start_s < r[0] < until]
        det = next((e for e in detections if mv.start_s <= e.time < until), None)
        if policy._plan_ct is None or not policy.beliefs:
            out.append(None)
            continue
        if det is not None:  # seen: scored at its last re-registration (or, with none, where the robot stopped)
            tr, belief, accepted = regs[-1] if regs else (max(det.time, mv.end_s), None, False)
            s0 = float(det.detail.get("break_s", 0.0))
        else:  # the move went unseen: the belief the scan went on with
            tr, accepted = mv.end_s, False
            belief = [b for b, since in zip(policy.beliefs, policy.belief_since) if since <= mv.start_s]
            belief = belief[-1] if belief else policy.beliefs[0]
            after = [fs for f, fs in zip(policy.frames, policy.frame_s) if f.time >= mv.start_s]
            if not after:
                out.append(None)
                continue
            s0 = float(after[0])
        if tr > t[-1]:
            out.append(None)
            continue
        i = min(int(np.searchsorted(t, tr)), len(t) - 1)
        plan = policy._plan_ct
        keep = plan.arc_length >= s0 - 1e-9
        xs = plan.positions[keep, 0]
        lo, hi = float(xs.min()), float(xs.max())
        stations = np.arange(lo, hi + 1e-9, TRE_STEP_M)
        if len(stations) == 0:
            out.append(None)
            continue
        rest = ph.artery_centerline(stations)
        true = _true_map(log["phantom"][i], log["articulation"][i])
        # the floor of any one rigid transform: the least-squares fit of the seen skin's true
        # motion (its top, rest → now), applied to the remaining artery
        skin = skin_template().points
        skin = skin[skin[:, 2] > 0.02]
        T_fit = _kabsch(skin, true(skin))
        floor = 1e3 * np.linalg.norm(rest @ T_fit[:3, :3].T + T_fit[:3, 3] - true(rest), axis=1)
        scores = {"mean": None, "max": None, "upper_arm": None, "forearm": None}
        if belief is not None:  # the estimate's own error (none: no pose was found at all)
            err = 1e3 * np.linalg.norm(belief.points(rest) - true(rest), axis=1)
            scores.update(mean=float(err.mean()), max=float(err.max()))
            for name, sel in (("upper_arm", stations < ph.params.elbow_x), ("forearm", stations >= ph.params.elbow_x)):
                scores[name] = float(err[sel].mean()) if sel.any() else None
        out.append({**scores, "detected": det is not None,
                    "accepted": bool(accepted),
                    "rigid_floor_mean": float(floor.mean()), "rigid_floor_max": float(floor.max())})
    return out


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
    e_meas, e_true, e_parts = [], [], []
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
        # Eq. 7 at each part's ground-truth marker, with the motion the pipeline believes:
        # from the belief in force before the move to its estimate after it
        regs = [r for r in policy.reregistrations if r[0] <= emc_events[k].time and r[0] > mv.start_s]
        before = [b for b, since in zip(policy.beliefs, policy.belief_since) if since <= mv.start_s]
        if regs and before:
            m0, m1 = log["part_markers"][i0], log["part_markers"][i1]
            pose0 = np.tile(np.eye(4), (2, 1, 1))
            pose0[:, :3, 3] = m0
            moved = regs[-1][1].poses(before[-1].rest_poses(pose0))[:, :3, 3]
            e_parts.append([1e3 * float(v) for v in np.linalg.norm(m1 - moved, axis=1)])
        else:
            e_parts.append(None)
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
        if config.motion_model == "parts":  # the stored trajectory is bent: the plan's own rest stations
            xs = policy._plan_ct.positions[[0, -1], 0]
        lo, hi = xs.min(), xs.max()
        bins = np.zeros(max(int(np.ceil((hi - lo) / 0.001)), 1), bool)
        for f in policy.frames:
            gt = us_gt.get(f.time)
            if gt is None or not gt[0]:
                continue
            x = _phantom_x(f.T_base_probe[:3, 3], gt[1], gt[2])
            k = int((x - lo) / 0.001)
            if 0 <= k < len(bins):
                bins[k] = True
        coverage = float(bins.mean())
    # stitched geometry against the true artery (after the last move)
    final_line = _true_centerline(log["phantom"][-1], log["articulation"][-1]) if len(t) else None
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
        "e_mc_parts_true_mm": e_parts,
        "path_tre_mm": path_tre(policy, log, config, applied),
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
