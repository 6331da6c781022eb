"""Confidence-correction ablation (paper Sec. IV, Fig. 10): the same static sweep over a
stretch of the arm with and without the Eq. 4–5 in-plane correction; prints the
fraction of scan time with the vessel fully in view (ground truth) for both.

    python scripts/ablation_confidence.py [--seeds 0 1] [--start 0.05] [--length 0.12] [--tilt 12] [--task fast_scan]

With the twin's own plan (normals within ~1° of the skin) the probe stays coupled and
the correction has little to do; `--tilt` gives the plan an in-plane tilt error, the
situation the paper's correction is for.
"""

from __future__ import annotations

import argparse
import sys

import russ_sim  # noqa: F401  (first: headless GL before mujoco)
from russ_sim.episode import run_episode
from russ_sim.config import load_task


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--start", type=float, default=0.05, help="sweep start along the planned path, m")
    ap.add_argument("--length", type=float, default=0.12, help="sweep length, m")
    ap.add_argument("--task", default="fast_scan")
    ap.add_argument("--tilt", type=float, default=0.0, help="in-plane tilt error of the plan, deg (plan_tilt_error_deg)")
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        for corr in (False, True):
            cfg = load_task(args.task, moves=0, confidence_correction=corr, sweep_start_m=args.start,
                            sweep_length_m=args.length, plan_tilt_error_deg=args.tilt)
            s = run_episode(seed=seed, config=cfg, progress=False, record=False).summary
            rows.append((seed, corr, s["vessel_in_view_fraction"], s["confidence_corrections"], s["force_mean_N"]))
            print(f"seed {seed}  correction {'on ' if corr else 'off'}  vessel fully in view "
                  f"{100 * s['vessel_in_view_fraction']:.1f} % of scan time  ({s['confidence_corrections']} corrections, "
                  f"force {s['force_mean_N']:.2f} N)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
