"""Motion trigger over whole episodes: false stops, detections and delays, each episode run
to the end of its sweep (the `motion` sweep stops at e_mc, so it never sees a stop after
the robot resumed).

    python scripts/eval_false_stops.py [--episodes 20] [--first-seed 0] [--workers 2]
                                       [--task motion_aware_scan] [--case 1|2] [--json FILE]

Prints one line per episode and the totals; exit status 1 unless every move was detected
within 0.35 s and no episode had a false stop.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from pathlib import Path

DELAY_GOAL_S = 0.35


def _episode(args: tuple[int, str, int]) -> dict:
    seed, task, case = args
    from russ_sim.episode import run_episode
    from russ_sim.config import load_task
    from russ_sim.threads import side_by_side

    side_by_side()
    import numpy as np

    res = run_episode(seed=seed, config=load_task(task, move_case=case), progress=False, record=False)
    s = res.summary
    keep = ("seed", "moves_applied", "moves_detected", "false_stops", "detection_delay_s", "resumed", "sweep_complete",
            "failure", "e_mc_true_mm", "sim_time_s", "wall_time_s")
    row = {k: s[k] for k in keep}
    row["stops"] = [(e["t"], e.get("dice")) for e in s["events"] if e["kind"] == "motion_detected"]
    # the monitor's lowest scores while the phantom stood still (ground truth; a margin to the thresholds)
    log, scores = res.log, np.array(res.policy.dice_log, dtype=float).reshape(-1, 3)
    moving_t = log["time"][log["moving"]]
    lag = 0.5  # s: Eq. 6 still compares a frame of the move this long after it
    still = np.array([not (moving_t.size and moving_t[0] <= t <= moving_t[-1] + lag) for t in scores[:, 0]], bool)
    row["still_min_whole"] = float(np.nanmin(scores[still, 1])) if still.any() else None
    row["still_min_slice"] = float(np.nanmin(scores[still, 2])) if still.any() else None
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--task", default="motion_aware_scan")
    ap.add_argument("--case", type=int, choices=(1, 2), default=1)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args()
    if a.episodes < 1 or a.workers < 1:
        raise SystemExit("--episodes and --workers must be >= 1")
    jobs = [(a.first_seed + i, a.task, a.case) for i in range(a.episodes)]
    rows = []
    with mp.get_context("spawn").Pool(a.workers, maxtasksperchild=1) as pool:
        for r in pool.imap(_episode, jobs):
            rows.append(r)
            d = ", ".join(f"{x:.2f}" for x in r["detection_delay_s"])
            print(f"seed {r['seed']:>4}: moves {r['moves_applied']}/{r['moves_detected']} detected, delay [{d}] s, "
                  f"false stops {r['false_stops']}, resumed {r['resumed']}, sweep complete {r['sweep_complete']}, "
                  f"lowest still scores {r['still_min_whole']:.4f} / {r['still_min_slice']:.4f}"
                  + (f", failure: {r['failure']}" if r["failure"] else ""), flush=True)
    applied = sum(r["moves_applied"] for r in rows)
    detected = sum(r["moves_detected"] for r in rows)
    false = sum(r["false_stops"] for r in rows)
    delays = [x for r in rows for x in r["detection_delay_s"]]
    complete = sum(bool(r["sweep_complete"]) for r in rows)
    floor_w = min(r["still_min_whole"] for r in rows if r["still_min_whole"] is not None)
    floor_s = min(r["still_min_slice"] for r in rows if r["still_min_slice"] is not None)
    print(f"\n{len(rows)} episodes ({a.task}, case {a.case}): moves {applied} applied / {detected} detected; "
          f"false stops {false}; delay max {max(delays, default=float('nan')):.2f} s (goal <= {DELAY_GOAL_S}); "
          f"sweeps complete {complete}/{len(rows)}; lowest score with the phantom still: whole mask {floor_w:.4f}, "
          f"slices {floor_s:.4f}")
    if a.json:
        from russ_sim.atomic import write_json

        write_json(Path(a.json), {"task": a.task, "case": a.case, "episodes": rows})
    ok = detected == applied and false == 0 and all(x <= DELAY_GOAL_S for x in delays)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
