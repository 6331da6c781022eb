"""Physics + control throughput beside raw `mj_step`, and the skin-contact accuracy.

    python scripts/bench_control.py [--seconds 2] [--repeats 7] [--out FILE.json]

Each figure is the best of interleaved raw/controlled runs (noise on a shared VM only adds
time); the JSON also keeps the median of the paired ratios.

Measured in one run on this machine:
  * raw `mj_step` on the composed scene, free space and in sliding contact;
  * the same with the impedance law at 100 Hz (+ 1 kHz first-order hold) and at 1 kHz;
  * the law and the wrench estimate per call;
  * how far the probe face stays from the true skin with the heightfield contact, and how
    far a convex-hull collision of the skin mesh would hold it off (the method not used).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from russ_sim.atomic import write_json
from russ_sim.control.scenarios import approach, slide
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.control import ControlLoop, Target, impedance_torques, robot_index
from russ_sim.control.wrench import WrenchEstimatorState, estimate_wrench
from russ_sim.phantom import ArmPhantom
from russ_sim.scene import build_model, reset_to_home


def _best_us(samples: list[float], steps: int) -> float:
    """Best of the repeats, per step (µs): machine noise only ever adds time (as timeit does)."""
    return float(np.min(samples)) / steps * 1e6


def bench_throughput(seconds: float, repeats: int) -> dict:
    model = build_model()
    data = mujoco.MjData(model)
    phantom = ArmPhantom()
    out: dict = {}
    n_steps = int(seconds / model.opt.timestep)

    # Free space: 50 mm steps back and forth from home.
    reset_to_home(model, data)
    loop = ControlLoop(model, data, control_hz=100)
    loop.step(Target(data.site_xpos[loop.index.site].copy(), np.array([0.38268343, 0, 0.92387953, 0]), 0.0), 10)
    free_state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, free_state, mujoco.mjtState.mjSTATE_INTEGRATION)
    p0 = data.site_xpos[loop.index.site].copy()
    q0 = np.empty(4)
    mujoco.mju_mat2Quat(q0, data.site_xmat[loop.index.site])

    # In contact: pressing 5 N on the skin, then sliding along the arm.
    R_ph, p_ph = phantom_pose(model, data)
    quat = probe_down_quat(R_ph)
    reset_to_home(model, data)
    loop = ControlLoop(model, data, control_hz=100)
    approach(loop, skin_point(phantom, R_ph, p_ph, -0.1, 0.0), quat, 5.0)
    contact_state = np.empty_like(free_state)
    mujoco.mj_getState(model, data, contact_state, mujoco.mjtState.mjSTATE_INTEGRATION)

    def run_controlled(state: np.ndarray, hz: float, contact: bool, log: np.ndarray | None = None) -> float:
        mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
        lp = ControlLoop(model, data, control_hz=hz)
        n_ctrl = n_steps // lp.decimation
        v = 0.01
        targets = []
        for k in range(n_ctrl):
            t = k * lp.control_dt
            if contact:
                targets.append(Target(skin_point(phantom, R_ph, p_ph, -0.1 + v * t, 0.0), quat, 5.0,
                                      np.r_[R_ph @ [v, 0, 0], 0, 0, 0]))
            else:
                side = 1.0 if int(t / 0.5) % 2 == 0 else -1.0
                targets.append(Target(p0 + side * np.array([0.0, 0.025, 0.0]), q0, 0.0))
        lp.step(targets[0])  # JIT-compiled kernels warm
        mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
        lp.reset()
        lp.ctrl_log = log
        t0 = time.perf_counter()
        for tg in targets:
            lp.step(tg)
        return time.perf_counter() - t0

    def run_raw(state: np.ndarray, ctrl: np.ndarray) -> float:
        """Replay the controlled run's torques open loop: the same path, physics only (the
        replay also writes data.ctrl each step, so the raw figure includes that cost)."""
        mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)
        t0 = time.perf_counter()
        for row in ctrl:
            data.ctrl[:7] = row
            mujoco.mj_step(model, data)
        return time.perf_counter() - t0

    for name, state, contact in (("free_space", free_state, False), ("sliding_contact", contact_state, True)):
        log100 = np.zeros((n_steps, 7))
        log1k = np.zeros((n_steps, 7))
        run_controlled(state, 100.0, contact, log100)
        run_controlled(state, 1000.0, contact, log1k)
        # Interleave raw and controlled runs so both see the same machine load; the
        # ratios are medians of paired runs.
        raw, c100, raw1k, c1k = [], [], [], []
        for _ in range(repeats):
            raw.append(run_raw(state, log100))
            c100.append(run_controlled(state, 100.0, contact))
            raw1k.append(run_raw(state, log1k))
            c1k.append(run_controlled(state, 1000.0, contact))
        raw_us = _best_us(raw, n_steps)
        c100_us, c1k_us, raw1k_us = _best_us(c100, n_steps), _best_us(c1k, n_steps), _best_us(raw1k, n_steps)
        out[name] = {
            "raw_mj_step_us": raw_us,
            "control100_us": c100_us,
            "control1000_us": c1k_us,
            "raw_rtf": 1e6 * model.opt.timestep / raw_us,
            "control100_rtf": 1e6 * model.opt.timestep / c100_us,
            "control1000_rtf": 1e6 * model.opt.timestep / c1k_us,
            "control100_over_raw": c100_us / raw_us,
            "control1000_over_raw": c1k_us / raw1k_us,
            "paired_ratio_median_100": float(np.median(np.array(c100) / np.array(raw))),
        }

    # Per-call costs of the law and the estimator.
    mujoco.mj_setState(model, data, contact_state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(model, data)
    idx = robot_index(model)
    tg = Target(data.site_xpos[idx.site].copy(), quat, 5.0)
    est_state = WrenchEstimatorState(data.qvel[:7].copy(), np.zeros(7))
    for fn, key in ((lambda: impedance_torques(model, data, tg, loop.gains, idx, contact_force=5.0), "law_us"),
                    (lambda: estimate_wrench(model, data, idx, est_state, 0.01), "wrench_estimate_us")):
        fn()
        t0 = time.perf_counter()
        for _ in range(2000):
            fn()
        out[key] = (time.perf_counter() - t0) / 2000 * 1e6
    return out


def bench_free_space() -> dict:
    """Gravity compensation drift and 50 mm Cartesian steps (the tests' criteria, as figures)."""
    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    sid = model.site("flange").id
    start = data.site_xpos[sid].copy()
    for _ in range(2000):
        data.ctrl[:7] = data.qfrc_bias[:7]
        mujoco.mj_step(model, data)
    drift = float(np.linalg.norm(data.site_xpos[sid] - start))
    worst_p, worst_r = 0.0, 0.0
    for u in ((0, 1, 0), (1, 0, 0), (0, 0, 1), (0.6, -0.6, -0.5)):
        reset_to_home(model, data)
        loop = ControlLoop(model, data)
        p0 = data.site_xpos[loop.index.site].copy()
        q0 = np.empty(4)
        mujoco.mju_mat2Quat(q0, data.site_xmat[loop.index.site])
        tg = Target(p0 + 0.05 * np.asarray(u) / np.linalg.norm(u), q0, 0.0)
        loop.step(tg, 100)
        for _ in range(50):
            loop.step(tg)
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, data.site_xmat[loop.index.site])
            worst_p = max(worst_p, float(np.linalg.norm(data.site_xpos[loop.index.site] - tg.position)))
            worst_r = max(worst_r, float(np.degrees(2 * np.arccos(min(1.0, abs(q @ q0))))))
    return {"gravity_drift_2s_mm": 1e3 * drift, "step50_error_after_1s_mm": 1e3 * worst_p,
            "step50_rotation_after_1s_deg": worst_r}


def bench_skin_contact() -> dict:
    """Face-to-skin gap with the heightfield, and the gap a convex-hull collision leaves."""
    import trimesh

    from russ_sim.phantom.files import skin_mesh_path

    r = slide(distance=0.10, speed=0.01, force=5.0, start=(-0.05, 0.0))
    hull = trimesh.load(skin_mesh_path()).convex_hull
    ph = ArmPhantom()
    x = np.linspace(-0.05, 0.05, 201)
    # Hull top along the path, by exact plane evaluation: max over hull facets' upper envelope.
    normals, offsets = hull.face_normals, np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0])
    up = normals[:, 2] > 1e-6
    # For a convex hull, the top surface at (x, y) is min over upward faces of the plane height.
    heights = (offsets[up][None, :] - normals[up, 0][None, :] * x[:, None]) / normals[up, 2][None, :]
    hull_top = heights.min(axis=1)
    true_top = ph.top_height(x, np.array([0.0]))[:, 0]
    return {
        "hfield_gap_min_mm": 1e3 * r.gap_min,
        "hfield_gap_max_mm": 1e3 * r.gap_max,
        "slide_force_min_N": r.force_min,
        "slide_force_max_N": r.force_max,
        "slide_lateral_max_mm": 1e3 * r.lateral_error_max,
        "hull_gap_max_mm": 1e3 * float(np.max(hull_top - true_top)),
        "hull_gap_mean_mm": 1e3 * float(np.mean(hull_top - true_top)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per timing run (default 2)")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved timing runs per figure, best taken (default 7)")
    ap.add_argument("--out", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args()
    if args.seconds <= 0 or args.repeats < 1:
        ap.error("--seconds must be > 0 and --repeats >= 1")
    res = {"throughput": bench_throughput(args.seconds, args.repeats), "free_space": bench_free_space(),
           "skin_contact": bench_skin_contact()}
    res["machine"] = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0],
                      "mujoco": mujoco.__version__}
    res["settings"] = {"seconds": args.seconds, "repeats": args.repeats, "timestep_s": 0.001}

    th = res["throughput"]
    print("Physics + control throughput (best of %d interleaved runs, %.0f s simulated each)" % (args.repeats, args.seconds))
    print(f"  {'scenario':<16} {'raw mj_step':>16} {'+ law 100 Hz':>22} {'+ law 1 kHz':>22}")
    for name in ("free_space", "sliding_contact"):
        t = th[name]
        print(f"  {name:<16} {t['raw_mj_step_us']:6.1f} µs {t['raw_rtf']:5.0f}x RT"
              f" {t['control100_us']:6.1f} µs {t['control100_rtf']:4.0f}x ({t['control100_over_raw']:.2f}x raw)"
              f" {t['control1000_us']:6.1f} µs {t['control1000_rtf']:4.0f}x ({t['control1000_over_raw']:.2f}x raw)")
    print(f"  law {th['law_us']:.1f} µs per call, wrench estimate {th['wrench_estimate_us']:.1f} µs per call")
    fs = res["free_space"]
    print(f"Free space: gravity compensation alone drifts {fs['gravity_drift_2s_mm']:.4f} mm in 2 s; after 50 mm steps "
          f"(4 directions) the error from 1.0 to 1.5 s stays ≤ {fs['step50_error_after_1s_mm']:.3f} mm and "
          f"≤ {fs['step50_rotation_after_1s_deg']:.3f}°")
    sc = res["skin_contact"]
    print("Skin contact, 100 mm slide at 10 mm/s with 5 N")
    print(f"  heightfield collision: face vs true skin {sc['hfield_gap_min_mm']:+.2f} … {sc['hfield_gap_max_mm']:+.2f} mm, "
          f"force {sc['slide_force_min_N']:.2f} … {sc['slide_force_max_N']:.2f} N, lateral ≤ {sc['slide_lateral_max_mm']:.2f} mm")
    print(f"  convex hull of the skin mesh (not used): sits up to {sc['hull_gap_max_mm']:.2f} mm "
          f"(mean {sc['hull_gap_mean_mm']:.2f} mm) above the true skin on the same path")
    if args.out:
        write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
