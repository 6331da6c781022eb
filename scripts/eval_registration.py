"""Print every figure of issue 5 against its goal: hand–eye, CT→camera, planned path,
re-registration over random moves, e_mc, crops, bad input.

    python scripts/eval_registration.py [--moves 50] [--seed 0] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time

from russ_sim.experiments import rig as rx

import numpy as np

from russ_sim.planning import map_trajectory, plan_trajectory
from russ_sim.registration import (
    PAPER_CROPS,
    CameraCloud,
    calibrate_in_twin,
    crop_principal,
    e_mc,
    register_clouds,
    register_ct,
    reregister,
    should_resume,
)
from russ_sim.registration.ct import crop_config
from russ_sim.scene import reset_to_home
from russ_sim.transforms import apply, invert


def handeye(seed: int) -> dict:
    t = time.perf_counter()
    r, T_true = calibrate_in_twin(seed=seed)
    E = invert(T_true) @ r.T_base_camera
    work = np.array([[0.58, y, 0.05] for y in (-0.25, 0.0, 0.25)])
    ws = np.linalg.norm(apply(r.T_base_camera, apply(invert(T_true), work)) - work, axis=1)
    out = dict(residual_mm=r.residual * 1e3, rot_err_deg=rx.rotation_deg(E), trans_err_mm=np.linalg.norm(E[:3, 3]) * 1e3,
               workspace_err_max_mm=ws.max() * 1e3, corners=len(r.corners_base), time_s=time.perf_counter() - t)
    print(f"hand-eye: {out['corners']} corners, residual {out['residual_mm']:.2f} mm, true error "
          f"{out['trans_err_mm']:.2f} mm / {out['rot_err_deg']:.3f} deg, at the phantom {out['workspace_err_max_mm']:.2f} mm "
          f"(goal < 2 mm)  [{out['time_s']:.1f} s]")
    return out, r.T_base_camera


def ct_registration(rig: rx.Rig, clean: bool) -> tuple[dict, np.ndarray]:
    rig.place()
    cloud = rig.cloud(clean=clean)
    t = time.perf_counter()
    ct = register_ct(cloud)
    dt = time.perf_counter() - t
    T_true = rig.T_base_phantom()
    E = invert(T_true) @ ct.T_base_ct
    mean, mx, _ = rx.artery_error(ct.T_base_ct, T_true)
    h = ct.result.rmse_history * 1e3
    label = "clean depth" if clean else "default noise"
    out = dict(points=len(cloud.points), success=ct.result.success, rmse_mm=ct.result.rmse * 1e3,
               fitness=ct.result.fitness, rot_err_deg=rx.rotation_deg(E), trans_err_mm=np.linalg.norm(E[:3, 3]) * 1e3,
               artery_err_mean_mm=mean * 1e3, artery_err_max_mm=mx * 1e3, icp_iterations=len(h),
               rmse_history_mm=h.round(4).tolist(), time_ms=dt * 1e3)
    print(f"CT->camera ({label}): P_c {out['points']} pts, success {out['success']}, final RMSE {out['rmse_mm']:.3f} mm, "
          f"fitness {out['fitness']:.2f}, true error {out['rot_err_deg']:.3f} deg / {out['trans_err_mm']:.2f} mm "
          f"(goal < 1 deg / < 2 mm), artery mean {out['artery_err_mean_mm']:.2f} max {out['artery_err_max_mm']:.2f} mm "
          f"[{dt * 1e3:.0f} ms]")
    print(f"  ICP residual per iteration (mm, {len(h)} it.): " + " ".join(f"{v:.3f}" for v in h))
    return out, ct.T_base_ct


def planning(rig: rx.Rig, T_base_ct: np.ndarray) -> dict:
    art, skin, normals = rx.template_base(T_base_ct)
    out = {}
    for rule in ("column", "global"):
        traj = plan_trajectory(art, skin, normals, z_rule=rule)
        pe = rx.path_error(traj.positions, traj.rotations[:, :, 2], rig.T_base_phantom())
        out[rule] = dict(poses=len(traj.positions), lateral_mean_mm=pe.lateral_mean * 1e3, lateral_max_mm=pe.lateral_max * 1e3,
                         normal_mean_deg=pe.normal_mean_deg, normal_max_deg=pe.normal_max_deg)
        tag = "ours: z_max over the skin above" if rule == "column" else "paper: global z_max"
        print(f"path ({tag}): {len(traj.positions)} poses, lateral offset mean {pe.lateral_mean * 1e3:.2f} max "
              f"{pe.lateral_max * 1e3:.2f} mm (goal mean < 2 mm); probe z vs true normal mean {pe.normal_mean_deg:.2f} "
              f"max {pe.normal_max_deg:.2f} deg (goal within 3 deg)")
    return out


def moves(rig: rx.Rig, T_base_ct: np.ndarray, n: int, seed: int, marker_every: int = 1, label: str = "") -> dict:
    rng = np.random.default_rng(seed)
    rig.place()  # the pose T_base_ct was registered at
    T_before = rig.T_base_phantom()
    marker_before = rig.marker()
    p_true_before = rig.marker_true()
    traj = plan_trajectory(*rx.template_base(T_base_ct))
    rows = []
    for k in range(n):
        move = rig.random_move(rng)
        after = rig.cloud()
        t = time.perf_counter()
        est = reregister(after, T_base_ct)
        dt = time.perf_counter() - t
        T_mc_true = rig.T_base_phantom() @ invert(T_before)
        art = apply(T_before, rx.artery_template().points)
        err = np.linalg.norm(apply(est.T_mc, art) - apply(T_mc_true, art), axis=1)
        rot = rx.rotation_deg(invert(T_mc_true) @ est.T_mc)
        mapped = map_trajectory(traj, est.T_mc, start=len(traj.positions) // 2)
        row = dict(move=[move[0] * 1e3, move[1] * 1e3, move[2]], success=est.result.success, reason=est.result.reason,
                   failure=est.result.failure, axis_margin=est.result.axis_margin,
                   fitness=est.result.fitness, rmse_mm=est.result.rmse * 1e3, fallback=est.used_fallback,
                   artery_err_max_mm=err.max() * 1e3, artery_err_mean_mm=err.mean() * 1e3, rot_err_deg=rot,
                   time_ms=dt * 1e3, mapped_poses=len(mapped.positions))
        if marker_every and k % marker_every == 0:
            try:
                m_after = rig.marker()
                row["e_mc_mm"] = e_mc(marker_before.position_base, m_after.position_base, est.T_mc) * 1e3
                row["e_mc_true_mm"] = e_mc(p_true_before, rig.marker_true(), est.T_mc) * 1e3
                row["resume"] = should_resume(row["e_mc_mm"] / 1e3)
            except ValueError as exc:  # marker out of view after the move: reported, not hidden
                row["marker_error"] = str(exc)
        rows.append(row)
        print(f"  move {k:2d} ({move[0] * 1e3:6.1f}, {move[1] * 1e3:6.1f} mm, {move[2]:6.1f} deg): "
              f"{'ok  ' if row['success'] else 'FAIL'} fit {row['fitness']:.2f} rmse {row['rmse_mm']:.2f} mm | "
              f"artery max {row['artery_err_max_mm']:.2f} mm, rot {rot:.2f} deg"
              + (f" | e_mc {row['e_mc_mm']:.2f} (true markers {row['e_mc_true_mm']:.2f}) mm" if "e_mc_mm" in row else "")
              + (" [RANSAC fallback]" if row["fallback"] else "") + f" [{dt * 1e3:.0f} ms] {row['reason']}")
    ok = np.array([r["success"] for r in rows])
    within = np.array([r["artery_err_max_mm"] < 2.0 and r["rot_err_deg"] < 1.0 for r in rows])
    silent = int(np.sum(ok & ~within))
    d_emc = [abs(r["e_mc_mm"] - r["e_mc_true_mm"]) for r in rows if "e_mc_mm" in r]
    times = np.array([r["time_ms"] for r in rows])
    summary = dict(moves=n, within_2mm_1deg=float(within.mean()), reported_failures=int((~ok).sum()),
                   silent_failures=silent, fallback=int(sum(r["fallback"] for r in rows)),
                   time_ms_median=float(np.median(times)), time_ms_max=float(times.max()),
                   e_mc_diff_max_mm=float(max(d_emc)) if d_emc else None,
                   e_mc_mean_mm=float(np.mean([r["e_mc_mm"] for r in rows if "e_mc_mm" in r])) if d_emc else None,
                   marker_not_visible=int(sum("marker_error" in r for r in rows)))
    ok_emc = [r["e_mc_mm"] for r in rows if "e_mc_mm" in r and r["success"]]
    summary["e_mc_mean_mm_successful"] = float(np.mean(ok_emc)) if ok_emc else None
    summary["e_mc_std_mm_successful"] = float(np.std(ok_emc)) if ok_emc else None
    summary["resumed"] = int(sum(r.get("resume", False) for r in rows))
    print(f"re-registration{label} over {n} moves: {within.mean() * 100:.0f} % within 2 mm / 1 deg (goal >= 95 %); "
          f"failures reported {summary['reported_failures']}, undetected (success but out of bounds) {silent}; "
          f"RANSAC fallback {summary['fallback']}; time median {summary['time_ms_median']:.0f} ms, max {summary['time_ms_max']:.0f} ms")
    if d_emc:
        print(f"e_mc{label}: {len(d_emc)} moves with the marker in view (not visible in {summary['marker_not_visible']}); "
              f"|detected − true markers| max {summary['e_mc_diff_max_mm']:.3f} mm (goal within 1 mm); e_mc over successful "
              f"re-registrations {summary['e_mc_mean_mm_successful']:.2f} ± {summary['e_mc_std_mm_successful']:.2f} mm "
              f"(paper 6.1 ± 1.6 / 6.9 ± 1.6 mm); resumed (e_mc < 1 cm) {summary['resumed']}")
    return dict(summary=summary, rows=rows)


def direct_moves(rig: rx.Rig, n: int, seed: int) -> dict:
    """The paper's way for comparison: register_clouds(before, after) on the two camera views."""
    rng = np.random.default_rng(seed)
    rig.place()
    before = rig.cloud()
    T_before = rig.T_base_phantom()
    within, ok, times = [], [], []
    for _ in range(n):
        rig.random_move(rng)
        after = rig.cloud()
        t = time.perf_counter()
        r = register_clouds(before.points, after.points, viewpoint=before.viewpoint)
        times.append(time.perf_counter() - t)
        T_mc_true = rig.T_base_phantom() @ invert(T_before)
        art = apply(T_before, rx.artery_template().points)
        err = np.linalg.norm(apply(r.T_target_source, art) - apply(T_mc_true, art), axis=1).max()
        within.append(err < 0.002 and rx.rotation_deg(invert(T_mc_true) @ r.T_target_source) < 1.0)
        ok.append(r.success)
    out = dict(moves=n, within_2mm_1deg=float(np.mean(within)), reported_success=float(np.mean(ok)),
               time_ms_median=float(np.median(times) * 1e3))
    print(f"register_clouds(before, after) directly (paper's way, {n} moves): {out['within_2mm_1deg'] * 100:.0f} % within "
          f"2 mm / 1 deg, success flag {out['reported_success'] * 100:.0f} %, median {out['time_ms_median']:.0f} ms")
    return out


def crops(rig: rx.Rig) -> dict:
    rig.place()
    cloud = rig.cloud()
    T_true = rig.T_base_phantom()
    out = {}
    for name, keep in PAPER_CROPS.items():
        pts = crop_principal(cloud.points, keep)
        ct = register_ct(CameraCloud(pts, cloud.plane, cloud.n_bbox, cloud.viewpoint), config=crop_config())
        _, mx, rot = rx.artery_error(ct.T_base_ct, T_true)
        E = invert(T_true) @ ct.T_base_ct
        trans = np.linalg.norm(E[:3, 3]) * 1e3
        out[name] = dict(points=len(pts), success=ct.result.success, rmse_mm=ct.result.rmse * 1e3,
                         fitness=ct.result.fitness, failure=ct.result.failure, axis_margin=ct.result.axis_margin,
                         icp_iterations=len(ct.result.rmse_history), rot_err_deg=rot,
                         trans_err_mm=trans, artery_err_max_mm=mx * 1e3,
                         silent=bool(ct.result.success and (trans > 5.0 or rot > 2.0)))
        print(f"crop {name:8s}: {len(pts)} pts, success {ct.result.success}, final RMSE {ct.result.rmse * 1e3:.3f} mm after "
              f"{len(ct.result.rmse_history)} ICP it., fitness {ct.result.fitness:.2f}, axis margin "
              f"{ct.result.axis_margin:.3f}, true error {rot:.2f} deg / {trans:.2f} mm, artery max {mx * 1e3:.2f} mm"
              + (" SILENT FAILURE" if out[name]["silent"] else "") + f" {ct.result.reason}")
    return out


def bad_input(rig: rx.Rig) -> dict:
    from russ_sim.registration import camera_cloud, detect_marker

    out = {}
    r = register_clouds(np.zeros((0, 3)), np.zeros((0, 3)))
    out["empty clouds"] = f"success={r.success}: {r.reason}"
    r = register_clouds(np.random.default_rng(0).normal(size=(10, 3)), np.random.default_rng(1).normal(size=(500, 3)))
    out["10-point cloud"] = f"success={r.success}: {r.reason}"
    frame = rig.camera.capture(rig.data, rig.rng)
    for name, call in (
        ("mask with no pixels", lambda: camera_cloud(frame.depth, frame.K, np.zeros(frame.depth.shape, bool), rig.T_base_camera)),
        ("marker not visible (512x384)", lambda: detect_marker(frame.rgb, frame.depth, frame.K, rig.T_base_camera)),
        ("NaN in a cloud", lambda: register_clouds(np.full((50, 3), np.nan), np.zeros((50, 3)))),
    ):
        try:
            call()
            out[name] = "no error (unexpected)"
        except ValueError as exc:
            out[name] = f"ValueError: {exc}"
    for k, v in out.items():
        print(f"bad input, {k}: {v}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--moves", type=int, default=50)
    ap.add_argument("--parked-moves", type=int, default=20, help="moves with the robot out of view (paper's case 1)")
    ap.add_argument("--direct-moves", type=int, default=10, help="moves for the paper's direct cloud-to-cloud variant")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = {}
    res["handeye"], T_base_camera = handeye(a.seed)
    rig = rx.Rig(T_base_camera, seed=a.seed)
    res["ct_clean"], _ = ct_registration(rig, clean=True)
    res["ct_noise"], T_base_ct = ct_registration(rig, clean=False)
    res["planning"] = planning(rig, T_base_ct)
    res["crops"] = crops(rig)
    print("case 2 of the paper: robot at its home pose above the arm (occluding part of it and, at times, the marker)")
    res["moves"] = moves(rig, T_base_ct, a.moves, a.seed + 1, label=" (robot over the arm)")
    if a.parked_moves:
        from russ_sim.registration.handeye import park_robot

        park_robot(rig.model, rig.data)
        print("case 1 of the paper: robot parked out of the camera's view")
        res["moves_parked"] = moves(rig, T_base_ct, a.parked_moves, a.seed + 2, label=" (robot out of view)")
        reset_to_home(rig.model, rig.data)
    if a.direct_moves:
        res["direct"] = direct_moves(rig, a.direct_moves, a.seed + 1)
    res["bad_input"] = bad_input(rig)
    rig.close()
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1, default=float)


if __name__ == "__main__":
    main()
