"""The golden episode: a short seeded episode with one phantom move, reduced to what must
repeat bit for bit — its summary (timing fields aside) and digests of every sensor frame
the policy observed.

Same seed ⇒ same episode: in another process, with the sensors rendered in a second
process or inline, on one thread or two. `tests/test_reproducibility.py` checks that, and
checks the digest against `tests/golden/episode.json`. A change that moves a seeded result
regenerates that file on purpose, with

    python -m russ_sim.golden --write tests/golden/episode.json

(`python -m russ_sim.golden --json FILE` writes the same record without comparing.)
The figures are those of this machine's kind (x86-64, the pinned numpy/MuJoCo/torch):
another CPU family may round differently.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from russ_sim.atomic import dumps, plain, write_text

# The summary's fields that measure the machine, not the episode.
TIMING_FIELDS = ("wall_time_s", "real_time_factor", "vessel_masks_wall_s", "compute_threads")
SENSOR_KEYS = ("rgb", "depth", "bmode")
CHECKPOINT_S = 1.0  # a digest of each stream every simulated second: where two runs part


def golden_settings() -> dict:
    """The episode: the fast preset, 6 cm of sweep, one move at 10-10.5 s, 19 simulated
    seconds (the move, its detection, the retreat, re-registration and the e_mc check)."""
    return dict(move_case=1, sweep_start_m=0.12, sweep_length_m=0.06, move_window_s=(10.0, 10.5),
                episode_s=19.0, sensor_latency_frames=1)


class FrameDigest:
    """Running digests of the observed sensor frames (BLAKE2b over the raw bytes)."""

    def __init__(self) -> None:
        self._h = {k: hashlib.blake2b(digest_size=16) for k in SENSOR_KEYS}
        self.checkpoints: list[dict] = []
        self._next = CHECKPOINT_S
        self.steps = 0

    def __call__(self, obs: dict, info: dict) -> None:
        self.steps += 1
        for k in SENSOR_KEYS:
            if k in obs:
                self._h[k].update(np.ascontiguousarray(obs[k]).tobytes())
        t = float(obs["time"][0])
        if t >= self._next - 1e-9:
            self.checkpoints.append({"t": round(t, 6), **self.digests()})
            self._next += CHECKPOINT_S

    def digests(self) -> dict:
        return {k: h.copy().hexdigest() for k, h in self._h.items()}


def episode_record(seed: int = 0, sensors: str = "inline", threads: int = 1) -> dict:
    """Run the golden episode and return its record: settings, summary without the timing
    fields, the summary's SHA-256, the frame digests and their per-second checkpoints."""
    from russ_sim.episode import run_episode
    from russ_sim.config import load_task

    if sensors not in ("inline", "process"):
        raise ValueError(f"sensors must be 'inline' or 'process', got {sensors!r}")
    config = load_task("fast_scan", **golden_settings(), sensor_process=sensors == "process")
    digest = FrameDigest()
    res = run_episode(seed=seed, config=config, progress=False, record=False, threads=threads, observe=digest)
    summary = {k: v for k, v in plain(res.summary).items() if k not in TIMING_FIELDS}
    text = json.dumps(summary, sort_keys=True)
    return {"seed": seed, "task": "fast_scan", "settings": plain(golden_settings()), "steps": digest.steps,
            "summary": summary, "summary_sha256": hashlib.sha256(text.encode()).hexdigest(),
            "frames": digest.digests(), "frame_checkpoints": digest.checkpoints}


def differences(a: dict, b: dict, path: str = "") -> list[str]:
    """Where two records (or any JSON values) differ, as 'path: a != b' lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}/{k}: only in one" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            out += differences(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m russ_sim.golden", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensors", choices=("inline", "process"), default="inline")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", metavar="FILE", help="write the record here")
    ap.add_argument("--write", metavar="FILE", help="regenerate the golden file (the record, seed 0 inline 1 thread)")
    ap.add_argument("--check", metavar="FILE", help="compare the record with this golden file; exit 1 if it differs")
    args = ap.parse_args(argv)
    rec = episode_record(args.seed, args.sensors, args.threads)
    for path in (args.json, args.write):
        if path:
            write_text(Path(path), dumps(rec, indent=1) + "\n")
            print(f"wrote {path}")
    print(f"summary {rec['summary_sha256'][:16]}  frames " + " ".join(f"{k} {v[:12]}" for k, v in rec["frames"].items()))
    if args.check:
        diff = differences(json.loads(Path(args.check).read_text()), json.loads(dumps(rec)))  # as written: tuples are lists
        print("\n".join(diff[:20]) if diff else f"matches {args.check}")
        return 1 if diff else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
