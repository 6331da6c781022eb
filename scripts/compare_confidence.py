"""russ_sim's confidence map beside MONAI's and beside general algebraic multigrid.

    pip install monai pyamg          # for this comparison only: not dependencies of russ_sim
    python scripts/compare_confidence.py [--repeats 3]

On three twin B-mode frames (550 × 375, the probe pressed on the arm as in
tests/test_confidence.py: above the artery; tilted and lightly pressed; over a shadow edge):
  * the largest difference between monai.data.UltrasoundConfidenceMap (defaults: B-mode,
    sinks on the whole bottom row, direct solve) and confidence_map(method="exact");
  * seconds per frame to solve russ_sim's system with conjugate gradients preconditioned by
    pyamg's smoothed aggregation and by Ruge–Stüben (MONAI's use_cg), setup included, to the
    relative residual of the fast path (confidence.TOL), and their error against the exact
    map — beside confidence_map(method="fast") and the direct solve. Medians of --repeats.
One thread (torch, numba); timings depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg, spsolve

from russ_sim.control import ControlLoop
from russ_sim.control.scenarios import approach
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.scene import build_model, reset_to_home
from russ_sim.sensors import UltrasoundProbe
from russ_sim.sensors.confidence import TOL, confidence_map, edge_weights
from russ_sim.threads import set_compute_threads

# (x along the arm m, offset across the artery m, tilt about probe x rad, force N)
FRAMES = [(-0.12, 0.0, 0.0, 5.0), (-0.161, 0.008, -0.144, 1.44), (-0.163, 0.010, 0.0, 7.82)]


def twin_frame(x_arm: float, dy: float, tilt: float, force: float) -> np.ndarray:
    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    R, p = phantom_pose(model, data)
    ph = ArmPhantom()
    centre = ph.artery_centerline(np.array([x_arm]))[0]
    quat = probe_down_quat(R)
    if tilt:
        Rp = np.empty(9)
        mujoco.mju_quat2Mat(Rp, quat)
        c, s = np.cos(tilt), np.sin(tilt)
        mujoco.mju_mat2Quat(quat, (Rp.reshape(3, 3) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])).ravel())
    approach(ControlLoop(model, data), skin_point(ph, R, p, x_arm, centre[1] + dy), quat, force)
    return UltrasoundProbe(model).render(data).image


def system(image: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """L_U x = b over the unseeded rows (top row seeded 1, bottom row 0), from russ_sim's weights."""
    H, W = image.shape
    w = edge_weights(np.asarray(image, dtype=np.float64))
    n = H - 2
    idx = np.arange(n * W).reshape(n, W)
    pairs = [(idx[:-1, :], idx[1:, :], w.vertical[1:-1, :]), (idx[:, :-1], idx[:, 1:], w.horizontal[1:-1, :]),
             (idx[:-1, :-1], idx[1:, 1:], w.diag_down_right[1:-1, :]),
             (idx[:-1, 1:], idx[1:, :-1], w.diag_down_left[1:-1, :])]
    rows = np.concatenate([np.r_[a.ravel(), b.ravel()] for a, b, _ in pairs])
    cols = np.concatenate([np.r_[b.ravel(), a.ravel()] for a, b, _ in pairs])
    vals = np.concatenate([-np.r_[v.ravel(), v.ravel()] for _, _, v in pairs])
    off = sp.csr_matrix((vals, (rows, cols)), shape=(n * W, n * W))
    # degree: every edge of an unseeded pixel, those to the seed rows included
    deg = np.zeros((H, W))
    for name, (di, dj) in (("vertical", (1, 0)), ("horizontal", (0, 1)), ("diag_down_right", (1, 1))):
        e = getattr(w, name)
        deg[di:, dj:] += e
        deg[:H - di, :W - dj] += e
    deg[1:, :-1] += w.diag_down_left
    deg[:-1, 1:] += w.diag_down_left
    L = (off + sp.diags(deg[1:-1].ravel())).tocsr()
    b = np.zeros((n, W))
    b[0, :] += w.vertical[0, :]
    b[0, 1:] += w.diag_down_right[0, :]
    b[0, :-1] += w.diag_down_left[0, :]
    return L, b.ravel()


def amg_cg(L: sp.csr_matrix, b: np.ndarray, kind: str) -> tuple[np.ndarray, int, float, float]:
    """CG preconditioned by pyamg (`kind`: "sa" smoothed aggregation, "rs" Ruge–Stüben):
    (x, iterations, setup s, total s)."""
    import pyamg

    t0 = time.perf_counter()
    ml = pyamg.smoothed_aggregation_solver(L) if kind == "sa" else pyamg.ruge_stuben_solver(L, coarse_solver="pinv")
    M = ml.aspreconditioner(cycle="V")
    t1 = time.perf_counter()
    count = [0]
    x, info = cg(L, b, rtol=TOL, maxiter=500, M=M, callback=lambda _: count.__setitem__(0, count[0] + 1))
    t2 = time.perf_counter()
    if info != 0:
        raise RuntimeError(f"pyamg {kind} + CG did not reach rtol {TOL} in 500 iterations (info {info})")
    return x, count[0], t1 - t0, t2 - t0


def main(argv: list[str] | None = None) -> int:
    from monai.data import UltrasoundConfidenceMap

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed solves per frame and method (median)")
    args = ap.parse_args(argv)
    set_compute_threads(1)
    monai_map = UltrasoundConfidenceMap()  # alpha 2, beta 90, gamma 0.05: russ_sim's defaults
    confidence_map(np.random.default_rng(0).random((550, 375)) * 255)  # compile the fast path first
    import os
    import platform

    import pyamg
    from monai import __version__ as monai_version

    print(f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; "
          f"monai {monai_version}, pyamg {pyamg.__version__}; CG to rtol {TOL:g}; times: median of {args.repeats}")
    print(f"{'frame':<34} {'|monai-exact|':>13} {'fast ms':>8} {'exact s':>8} "
          f"{'SA+CG s (setup, it, err)':>26} {'RS+CG s (setup, it, err)':>26}")
    for spec in FRAMES:
        image = twin_frame(*spec)
        exact = confidence_map(image, method="exact")
        d_monai = float(np.abs(monai_map(image.astype(np.float64)) - exact).max())
        L, b = system(image)
        direct = np.clip(spsolve(L.tocsc(), b).reshape(-1, image.shape[1]), 0, 1)
        if not np.allclose(direct, exact[1:-1], atol=1e-6):  # the system here is russ_sim's own
            raise RuntimeError(f"assembled system differs from confidence_map's: {np.abs(direct - exact[1:-1]).max()}")
        t_fast, t_exact, sa, rs = [], [], [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            confidence_map(image)
            t_fast.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            confidence_map(image, method="exact")
            t_exact.append(time.perf_counter() - t0)
            sa.append(amg_cg(L, b, "sa"))
            rs.append(amg_cg(L, b, "rs"))

        def row(runs):
            x, it, setup, _ = runs[0]
            err = float(np.abs(np.clip(x.reshape(-1, image.shape[1]), 0, 1) - exact[1:-1]).max())
            return f"{np.median([r[3] for r in runs]):.2f} ({np.median([r[2] for r in runs]):.2f}, {it}, {err:.1e})"

        label = f"x {spec[0]:+.3f} dy {spec[1]:+.3f} tilt {spec[2]:+.2f} {spec[3]:.1f} N"
        print(f"{label:<34} {d_monai:>13.1e} {1e3 * np.median(t_fast):>8.1f} {np.median(t_exact):>8.2f} "
              f"{row(sa):>26} {row(rs):>26}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
