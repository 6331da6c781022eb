"""russ-sim command line.

    russ-sim run [--seed S] [--out DIR]   main job: press and slide the probe on the phantom
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _write_json_atomic(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def cmd_run(args: argparse.Namespace) -> int:
    from russ_sim.bench.contact import press, slide

    rng = np.random.default_rng(args.seed)
    # A random start on the arm's upper part, reproducible from the seed.
    x0 = float(rng.uniform(-0.20, 0.20 - args.distance))
    y0 = float(rng.uniform(-0.005, 0.005))
    t0 = time.perf_counter()
    print(f"russ-sim run: seed {args.seed}; pressing {args.force:g} N at phantom x = {x0 * 1e3:.0f} mm ...", flush=True)
    p = press(force=args.force, station=(x0, y0))
    print(f"russ-sim run: sliding {args.distance * 1e3:.0f} mm at {args.speed * 1e3:.0f} mm/s ...", flush=True)
    s = slide(distance=args.distance, speed=args.speed, force=args.force, start=(x0, y0))
    wall = time.perf_counter() - t0
    rows = [
        ("press: contact force (MuJoCo)", f"{p.force_true:.3f} ± {p.force_true_std:.3f} N", f"desired {p.desired_force:g} N"),
        ("press: force error", f"{abs(p.force_true - p.desired_force):.3f} N", "goal < 0.5 N"),
        ("press: wrench estimate vs contact", f"{100 * p.wrench_error_rel:.2f} %", "goal < 10 %"),
        ("press: tissue indentation", f"{p.indentation * 1e3:.2f} mm", f"{p.tissue_stiffness / 1000:.2f} N/mm"),
        ("slide: lateral error max", f"{s.lateral_error_max * 1e3:.3f} mm", "goal < 2 mm"),
        ("slide: contact force range", f"{s.force_min:.2f} … {s.force_max:.2f} N", "goal 4 … 6 N"),
        ("slide: face vs true skin (in contact)", f"{s.gap_min * 1e3:+.2f} … {s.gap_max * 1e3:+.2f} mm", "goal within ±1 mm"),
        ("slide: time in contact", f"{100 * s.contact_fraction:.1f} %", ""),
    ]
    width = max(len(r[0]) for r in rows)
    print()
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>22}   {note}")
    sim = p.sim_time + s.sim_time
    print(f"\n  simulated {sim:.1f} s of physics in {wall:.1f} s wall time ({sim / wall:.1f}x real time, incl. metrics)")
    if args.out:
        out = Path(args.out)
        _write_json_atomic(out / "press_slide.json", {
            "seed": args.seed, "station_m": [x0, y0],
            "press": {k: float(v) for k, v in p._asdict().items()},
            "slide": {k: float(v) for k, v in s._asdict().items() if np.ndim(v) == 0},
        })
        print(f"  wrote {out / 'press_slide.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="russ-sim", description="russ_sim: robotic ultrasound digital twin")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="main job: press and slide the probe on the arm phantom, print force/tracking figures")
    run.add_argument("--seed", type=int, default=0, help="random seed of the start station (default 0)")
    run.add_argument("--out", type=str, default=None, help="folder for press_slide.json (optional)")
    run.add_argument("--force", type=float, default=5.0, help="desired contact force, N (default 5)")
    run.add_argument("--distance", type=float, default=0.10, help="slide length, m (default 0.10)")
    run.add_argument("--speed", type=float, default=0.01, help="slide speed, m/s (default 0.01)")
    run.set_defaults(func=cmd_run)
    args = ap.parse_args(argv)
    if args.command == "run":
        if not (0 < args.force <= 30):
            ap.error(f"--force must be in (0, 30] N, got {args.force}")
        if not (0 < args.distance <= 0.3):
            ap.error(f"--distance must be in (0, 0.3] m, got {args.distance}")
        if not (0 < args.speed <= 0.05):
            ap.error(f"--speed must be in (0, 0.05] m/s, got {args.speed}")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
