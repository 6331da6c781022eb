"""`russ-sim sweep`: run one experiment's episodes on a local process pool (default) or
a Ray cluster, appending each finished episode to DIR/results.jsonl as it arrives.

Resuming: a re-run with the same DIR reads results.jsonl, skips every episode already
finished and runs the rest; a line cut short by a kill is dropped (the file is rewritten
without it, atomically). Failed episodes are recorded with their traceback, reported,
and retried by the next run. DIR/sweep.json pins the experiment and its settings so a
resume cannot mix two different sweeps in one file.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path

from russ_sim.atomic import dumps, write_text

RESULTS = "results.jsonl"
MANIFEST = "sweep.json"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("russ_sim")
    except PackageNotFoundError:  # running from a source tree that was not installed
        return "unknown"


def read_results(out: Path, repair: bool = False) -> list[dict]:
    """Every complete line of DIR/results.jsonl (in order). A trailing line cut short by a
    kill is dropped; with repair=True the file is rewritten without it."""
    path = Path(out) / RESULTS
    if not path.exists():
        return []
    rows, good, bad = [], [], 0
    with open(path) as f:
        for line in f:
            if not line.endswith("\n"):
                bad += 1  # the last write never finished
                continue
            try:
                rows.append(json.loads(line))
                good.append(line)
            except json.JSONDecodeError:
                bad += 1
    if bad and repair:
        print(f"russ-sim sweep: dropping {bad} incomplete line(s) of {path}", file=sys.stderr)
        write_text(path, "".join(good))
    return rows


def finished(rows: Iterable[dict]) -> dict[str, dict]:
    """key → the latest successful row of each finished episode."""
    done = {}
    for r in rows:
        if r.get("status") == "ok":
            done[r["key"]] = r
    return done


def _append(path: Path, row: dict) -> None:
    line = dumps(row) + "\n"
    with open(path, "a") as f:  # one write of one whole line, then to disk
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def _worker_init() -> None:
    # One thread per worker: the episodes are sequential loops, both cores are taken by
    # the workers, and Open3D's ICP gives the same result for the same seed single-threaded.
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("MUJOCO_GL", "egl")
    from russ_sim.threads import side_by_side

    side_by_side()


def run_one(experiment: str, spec: dict, tiny: bool) -> dict:
    """Run one episode in this process; returns its results line (status ok or error)."""
    from russ_sim.experiments.paper import EXPERIMENTS

    if os.environ.get("OMP_NUM_THREADS") != "1":
        _worker_init()
    t0 = time.perf_counter()
    row = {"experiment": experiment, "key": spec["key"], "seed": spec["seed"], "params": spec["params"],
           "tiny": tiny, "version": _version(), "host": socket.gethostname(), "pid": os.getpid()}
    try:
        result, config = EXPERIMENTS[experiment].run(spec, tiny)
        row.update(status="ok", result=result, config=config)
    except Exception:  # noqa: BLE001 — recorded with its traceback and reported by the sweep
        row.update(status="error", error=traceback.format_exc())
    row["wall_s"] = time.perf_counter() - t0
    row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return row


def _check_manifest(out: Path, experiment: str, tiny: bool) -> None:
    path = out / MANIFEST
    want = {"experiment": experiment, "tiny": tiny}
    if path.exists():
        have = json.loads(path.read_text())
        clash = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if clash:
            raise ValueError(f"{out} holds a different sweep ({', '.join(f'{k}: {a!r} there, {b!r} asked' for k, (a, b) in clash.items())}); "
                             "use another --out or the same settings")
        return
    write_text(path, json.dumps({**want, "version": _version(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                    "python": platform.python_version(), "machine": platform.platform(),
                                    "cpu_count": os.cpu_count()}, indent=2) + "\n")


def _pool_map(experiment: str, todo: list[dict], tiny: bool, workers: int) -> Iterable[dict]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: MuJoCo's GL contexts and torch threads do not survive a fork
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init) as pool:
        futures = [pool.submit(run_one, experiment, s, tiny) for s in todo]
        for fut in as_completed(futures):
            yield fut.result()


def _ray_map(experiment: str, todo: list[dict], tiny: bool, workers: int, address: str) -> Iterable[dict]:
    try:
        import ray
    except ImportError:
        raise SystemExit("russ-sim sweep --ray needs Ray: pip install 'russ_sim[ray]'") from None
    env = {"OMP_NUM_THREADS": "1", "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1"),
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": env})
        else:
            ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": env})
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        pending = [task.remote(experiment, s, tiny) for s in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_sweep(experiment: str, out: Path, episodes: int | None = None, workers: int = 2, ray_address: str | None = None,
              tiny: bool = False, on_row: Callable[[dict], None] | None = None) -> dict:
    """Run the episodes of `experiment` not yet in out/results.jsonl; then write the report.
    Returns {"ran", "skipped", "failed", "report"}."""
    from russ_sim.experiments.paper import EXPERIMENTS
    from russ_sim.experiments.report import write_report

    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; valid: {', '.join(EXPERIMENTS)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    exp = EXPERIMENTS[experiment]
    n = exp.default_episodes if episodes is None else episodes
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_manifest(out, experiment, tiny)
    specs = exp.episodes(n, tiny)
    done = finished(read_results(out, repair=True))
    todo = [s for s in specs if s["key"] not in done]
    skipped = len(specs) - len(todo)
    if skipped:
        print(f"russ-sim sweep: {skipped} of {len(specs)} episode(s) already finished in {out}; running {len(todo)}",
              file=sys.stderr)
    failed = []
    if todo:
        rows = (_ray_map(experiment, todo, tiny, workers, ray_address) if ray_address
                else _pool_map(experiment, todo, tiny, workers))
        for row in rows:
            _append(out / RESULTS, row)
            if row["status"] != "ok":
                failed.append(row)
                print(f"russ-sim sweep: episode {row['key']} FAILED:\n{row['error']}", file=sys.stderr)
            if on_row is not None:
                on_row(row)
    report = write_report(out, experiment, [s["key"] for s in specs])
    return {"ran": len(todo), "skipped": skipped, "failed": len(failed), "report": report}
