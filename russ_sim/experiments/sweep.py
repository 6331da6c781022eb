"""`russ-sim sweep`: run one experiment's episodes on a local process pool (default) or
a Ray cluster, appending each finished episode to DIR/results.jsonl as it arrives.

Resuming: a re-run with the same DIR reads results.jsonl, skips every episode already
finished and runs the rest; a line cut short by a kill is dropped (the file is rewritten
without it, atomically). Failed episodes are recorded with their traceback, reported,
and retried by the next run. A line that parses but is not a results row (hand-edited,
keys missing) is reported with its line number, moved to DIR/results.rejected.jsonl and its
episode run again. DIR/sweep.json pins the experiment, its settings (--set) and its grid
(--grid, or its one-at-a-time arms, --arm) so a resume cannot mix two different sweeps in one file.

Ablations: `settings` apply to every episode, `grid` makes arms (the cartesian product of its
values) or `vary` makes them one at a time (a reference and one arm per setting changed),
each arm running the same episodes (seeds); an arm's episode keys are `ARM/KEY` (the
reference's the plain key) and its rows carry `arm` (its values) and `settings` (all of them).

Processes: pool workers end with their driver (parent-death signal and a parent-pid
watch), and a SIGTERM to the driver stops the pool at once (finished episodes are on
disk). Under Ray, `workers` bounds the tasks in flight, and an address that cannot be
reached fails within RAY_CONNECT_TIMEOUT_S.
"""

from __future__ import annotations

import ctypes
import json
import os
import platform
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path

from russ_sim.atomic import dumps, write_text

RESULTS = "results.jsonl"
REJECTED = "results.rejected.jsonl"
MANIFEST = "sweep.json"
ROW_KEYS = ("experiment", "key", "seed", "params", "status", "version", "wall_s")  # in every row run_one writes
STATUS_KEYS = {"ok": ("result", "config"), "error": ("error",)}
RAY_CONNECT_TIMEOUT_S = 10.0
PARENT_POLL_S = 1.0
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("russ_sim")
    except PackageNotFoundError:  # running from a source tree that was not installed
        return "unknown"


def row_problem(row) -> str | None:
    """Why `row` (a parsed line) is not a results row, or None if it is one."""
    if not isinstance(row, dict):
        return f"a JSON {type(row).__name__}, not an object"
    missing = [k for k in ROW_KEYS if k not in row]
    if not missing and row["status"] not in STATUS_KEYS:
        return f"status {row['status']!r} (valid: {', '.join(STATUS_KEYS)})"
    missing += [k for k in STATUS_KEYS.get(row.get("status"), ()) if k not in row]
    if missing:
        return f"missing key(s) {', '.join(missing)}"
    if not isinstance(row["key"], str):
        return f"key {row['key']!r} is not a string"
    return None


def read_results(out: Path, repair: bool = False) -> list[dict]:
    """Every complete results row of DIR/results.jsonl (in order). A trailing line cut short
    by a kill is dropped; a line that is not a results row is reported on stderr and left
    out. With repair=True the file is rewritten without either, the rows that parsed but
    are not results going to DIR/results.rejected.jsonl."""
    path = Path(out) / RESULTS
    if not path.exists():
        return []
    rows, good, cut, rejected = [], [], 0, []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if not line.endswith("\n"):
                cut += 1  # the last write never finished
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                cut += 1
                continue
            problem = row_problem(row)
            if problem is not None:
                rejected.append(line)
                print(f"russ-sim sweep: {path} line {number} is not a results row ({problem}): "
                      f"ignored, its episode counts as not finished", file=sys.stderr)
                continue
            rows.append(row)
            good.append(line)
    if (cut or rejected) and repair:
        if cut:
            print(f"russ-sim sweep: dropping {cut} incomplete line(s) of {path}", file=sys.stderr)
        if rejected:
            with open(path.parent / REJECTED, "a") as f:
                f.write("".join(rejected))
            print(f"russ-sim sweep: moved {len(rejected)} line(s) that are not results rows to "
                  f"{path.parent / REJECTED}", file=sys.stderr)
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


def _die_with_parent(parent_pid: int) -> None:
    """End this process when `parent_pid` (the sweep's driver) is gone: SIGKILL from the
    kernel at its death (Linux), and a thread that polls the parent pid (other systems,
    and a driver that died before the signal was set)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            print(f"russ-sim sweep: worker {os.getpid()}: prctl(PR_SET_PDEATHSIG) failed "
                  f"({os.strerror(ctypes.get_errno())}); the parent watch remains", file=sys.stderr)
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="russ_sim-sweep-parent-watch", daemon=True).start()


def _pool_worker_init(parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    _worker_init()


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
           "arm": spec.get("arm", {}), "settings": spec.get("settings", {}), "tiny": tiny, "version": _version(),
           "host": socket.gethostname(), "pid": os.getpid()}
    try:
        result, config = EXPERIMENTS[experiment].run(spec, tiny)
        row.update(status="ok", result=result, config=config)
    except Exception:  # noqa: BLE001 — recorded with its traceback and reported by the sweep
        row.update(status="error", error=traceback.format_exc())
    row["wall_s"] = time.perf_counter() - t0
    row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return row


def _check_manifest(out: Path, experiment: str, tiny: bool, settings: dict | None = None,
                    grid: dict | None = None, vary: list | None = None) -> None:
    path = out / MANIFEST
    want = {"experiment": experiment, "tiny": tiny, "settings": settings or {}, "grid": grid or {}}
    if vary:
        want["arms"] = vary
    if path.exists():
        have = json.loads(path.read_text())
        have.setdefault("settings", {})  # a manifest without these keys: no settings, no grid
        have.setdefault("grid", {})
        if "arms" in have and "arms" not in want:
            want["arms"] = []
        clash = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if clash:
            raise ValueError(f"{out} holds a different sweep ({', '.join(f'{k}: {a!r} there, {b!r} asked' for k, (a, b) in clash.items())}); "
                             "use another --out or the same experiment, --tiny, --set, --grid and --arm")
        return
    write_text(path, json.dumps({**want, "version": _version(), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                    "python": platform.python_version(), "machine": platform.platform(),
                                    "cpu_count": os.cpu_count()}, indent=2) + "\n")


def _stop_workers(pool) -> None:
    """Cancel what has not started and kill the workers now (their episodes are lost)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() clears it
    for proc in procs:
        if proc.is_alive():
            proc.kill()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.join(timeout=5)


def _pool_map(experiment: str, todo: list[dict], tiny: bool, workers: int) -> Iterable[dict]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: MuJoCo's GL contexts and torch threads do not survive a fork
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_pool_worker_init, initargs=(os.getpid(),))
    finished_all = False
    try:
        futures = [pool.submit(run_one, experiment, s, tiny) for s in todo]
        for fut in as_completed(futures):
            yield fut.result()
        finished_all = True
    finally:
        if finished_all:
            pool.shutdown(wait=True)
        else:  # an error, a SIGTERM or the caller stopped reading
            _stop_workers(pool)


def in_flight(items: Iterable, limit: int, submit: Callable, wait_one: Callable) -> Iterable:
    """Results of submit(item) for each item, with at most `limit` submitted and not yet
    returned by wait_one(pending) → (result, still_pending)."""
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    queue, pending = list(items), []
    while queue or pending:
        while queue and len(pending) < limit:
            pending.append(submit(queue.pop(0)))
        result, pending = wait_one(pending)
        yield result


def _ray_address(address: str) -> tuple[str, int] | None:
    """(host, port) of a remote Ray address, None for "local" and "auto"."""
    if address in ("local", "auto"):
        return None
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--ray: ADDRESS must be local, auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


def _check_reachable(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Refuse a Ray address whose port does not accept a connection within timeout_s
    (ray.init retries such an address for minutes)."""
    hp = _ray_address(address)
    if hp is None:
        return
    try:
        socket.create_connection(hp, timeout=timeout_s).close()
    except OSError as e:
        raise ValueError(f"--ray {address}: cannot connect to {hp[0]}:{hp[1]} within {timeout_s:.0f} s "
                         f"({e.strerror or e}); is the Ray cluster running there?") from None


def _ray_map(experiment: str, todo: list[dict], tiny: bool, workers: int, address: str,
             fn: Callable[[str, dict, bool], dict] = run_one) -> Iterable[dict]:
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
    task = ray.remote(num_cpus=1, max_retries=0)(fn)
    pending: list = []

    def wait_one(refs: list):
        done, rest = ray.wait(refs, num_returns=1)
        pending[:] = rest
        return ray.get(done[0]), rest

    def submit(spec: dict):
        ref = task.remote(experiment, spec, tiny)
        pending.append(ref)
        return ref

    finished_all = False
    try:
        yield from in_flight(todo, workers, submit, wait_one)
        finished_all = True
    finally:
        if not finished_all:
            for ref in pending:
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


class _Terminated(SystemExit):
    pass


def _on_sigterm(signum, frame) -> None:
    raise _Terminated(128 + signum)


def arm_specs(specs: list[dict], arms: list[dict]) -> list[dict]:
    """Every episode of `specs` in every arm, arm after arm for each episode (so the pairs of a
    cut-short sweep are complete); keys `ARM/KEY` when there is a grid."""
    return [{**s, "key": f"{a['label']}/{s['key']}" if a["label"] else s["key"], "arm": a["arm"],
             "settings": a["settings"]} for s in specs for a in arms]


def run_sweep(experiment: str, out: Path, episodes: int | None = None, workers: int = 2, ray_address: str | None = None,
              tiny: bool = False, on_row: Callable[[dict], None] | None = None, settings: dict | None = None,
              grid: dict | None = None, vary: list | None = None) -> dict:
    """Run the episodes of `experiment` not yet in out/results.jsonl; then write the report.
    `settings`: {key: value} for every episode; `grid`: {key: [values]}, one arm per
    combination; `vary`: [{key: value}], a reference arm and one arm per item, each differing
    from it in that setting (russ_sim.experiments.ablation; validated before anything is written).
    Returns {"ran", "skipped", "failed", "report", "arms"}."""
    from russ_sim.experiments.ablation import make_arms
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
    settings, grid, arms = make_arms(experiment, settings, grid, tiny, vary)
    if ray_address:
        _check_reachable(ray_address)  # before any file is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_manifest(out, experiment, tiny, settings, grid, [a["arm"] for a in arms[1:]] if vary else None)
    specs = arm_specs(exp.episodes(n, tiny), arms)
    done = finished(read_results(out, repair=True))
    todo = [s for s in specs if s["key"] not in done]
    skipped = len(specs) - len(todo)
    if skipped:
        print(f"russ-sim sweep: {skipped} of {len(specs)} episode(s) already finished in {out}; running {len(todo)}",
              file=sys.stderr)
    failed = []
    if todo:
        # SIGTERM (default action: die at once) stops the workers and leaves the finished
        # episodes on disk; a handler the caller installed is kept
        catch = (threading.current_thread() is threading.main_thread()
                 and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL)
        if catch:
            signal.signal(signal.SIGTERM, _on_sigterm)
        try:
            rows = (_ray_map(experiment, todo, tiny, workers, ray_address) if ray_address
                    else _pool_map(experiment, todo, tiny, workers))
            try:
                for row in rows:
                    _append(out / RESULTS, row)
                    if row["status"] != "ok":
                        failed.append(row)
                        print(f"russ-sim sweep: episode {row['key']} FAILED:\n{row['error']}", file=sys.stderr)
                    if on_row is not None:
                        on_row(row)
            finally:
                rows.close()  # stops the workers unless every episode came back
        except _Terminated:
            print(f"russ-sim sweep: terminated (SIGTERM); the finished episodes are in {out / RESULTS}, "
                  "re-run to resume", file=sys.stderr)
            raise
        finally:
            if catch:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
    report = write_report(out, experiment, [s["key"] for s in specs],
                          arms=[{**a, "keys": [s["key"] for s in specs if s["arm"] == a["arm"]]} for a in arms]
                          if len(arms) > 1 else None, settings=settings)
    return {"ran": len(todo), "skipped": skipped, "failed": len(failed), "report": report, "arms": len(arms)}
