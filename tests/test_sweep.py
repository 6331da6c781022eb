"""`russ-sim sweep`: every experiment runs at tiny size and writes results + report; a
killed sweep resumes without recomputing or losing finished episodes; Ray gives the same
per-episode results as the local pool for the same seeds."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from russ_sim.experiments import EXPERIMENTS, read_results, run_sweep
from russ_sim.experiments.sweep import RESULTS

TIMING_KEYS = {"time_ms", "wall_time_s", "vessel_masks_wall_s", "real_time_factor", "ms_median", "ms_mean", "ms_std"}


def _strip_timing(obj):
    """Results without wall-clock figures (they differ run to run by nature)."""
    if isinstance(obj, dict):
        return {k: _strip_timing(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    return obj


@pytest.mark.slow
@pytest.mark.parametrize("experiment", list(EXPERIMENTS))
def test_each_experiment_runs_tiny_and_reports(experiment, tmp_path):
    r = run_sweep(experiment, tmp_path, episodes=1, workers=1, tiny=True)
    assert r["failed"] == 0, (tmp_path / RESULTS).read_text()
    rows = read_results(tmp_path)
    expected = len(EXPERIMENTS[experiment].episodes(1, True))
    assert len(rows) == expected == r["ran"]
    assert all(row["status"] == "ok" and row["tiny"] and row["version"] for row in rows)
    assert all(row["config"] for row in rows)  # the resolved settings travel with each result
    report = (tmp_path / "report.md").read_text()
    assert f"{expected} of {expected} episodes finished" in report
    for png in [line.split("(")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]:
        assert (tmp_path / png).stat().st_size > 5000, png
    # the figure each experiment is about is in the results, with a physical value
    res = rows[0]["result"]
    if experiment == "segmentation":
        assert 0.5 < res["backends"]["learned"]["dice_mean"] <= 1.0
    elif experiment == "icp-convergence":
        assert res["success"] and res["trans_err_mm"] < 5.0 and res["rmse_history_mm"]
    elif experiment == "icp-crop":
        assert set(res) == {"10%", "20%", "40%", "10%+90%"}
    elif experiment == "confidence":
        assert 0.0 <= res["vessel_in_view_fraction"] <= 1.0
    elif experiment == "motion":
        assert res["moves_detected"] == 1 and res["e_mc_true_mm"][0] < 10.0
        cases = {r["params"]["case"]: r["result"] for r in rows}
        for c, label in ((1, "robot away"), (2, "robot in contact")):  # each case's row carries its own e_mc
            emc = cases[c]["e_mc_mm"][0]
            assert f"| {c} ({label}) | 1 | 1 | {'—' if emc is None else f'{emc:.2f} ± 0.00'} |" in report
    elif experiment == "stitching":
        assert res["stitch_gap_mm"]["none"] is not None and res["stitch_gap_mm"]["none"] > res["stitch_gap_mm"]["registration"]
    elif experiment == "articulated":  # the same flexion: the part-wise pipeline follows it, no rigid fit can
        by = {r["params"]["model"]: r["result"] for r in rows}
        parts = by["parts"]["path_tre_mm"][0]
        assert by["parts"]["sweep_complete"] and parts["accepted"] and parts["max"] < 2.0, parts
        assert by["rigid"]["path_tre_mm"][0]["rigid_floor_max"] > 2.0
        assert "| flexion | parts | 1 | 1 | 1 | 1 (100 %) |" in report


def test_bad_input_is_refused(tmp_path):
    with pytest.raises(ValueError, match="valid: segmentation, icp-convergence"):
        run_sweep("no-such-experiment", tmp_path)
    with pytest.raises(ValueError, match="workers"):
        run_sweep("icp-convergence", tmp_path, workers=0)
    (tmp_path / "sweep.json").write_text(json.dumps({"experiment": "motion", "tiny": False}))
    with pytest.raises(ValueError, match="different sweep"):
        run_sweep("icp-convergence", tmp_path, episodes=1, tiny=True)


def _sweep_cmd(out: Path, episodes: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "russ_sim.cli", "sweep", "icp-convergence", "--episodes", str(episodes),
            "--tiny", "--workers", "1", "--out", str(out), *extra]


@pytest.mark.slow
def test_killed_sweep_resumes_without_recomputing(tmp_path):
    out = tmp_path / "sweep"
    proc = subprocess.Popen(_sweep_cmd(out, 4), start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    results = out / RESULTS
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_text().count("\n") >= 1:
            break
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole sweep, workers included, mid-way
    proc.wait()
    before = read_results(out)
    assert 1 <= len(before) < 4, "the sweep should have been killed mid-way"
    with open(results, "a") as f:  # a write the kill cut short
        f.write('{"experiment": "icp-convergence", "key": "pose-0')
    done = subprocess.run(_sweep_cmd(out, 4), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"{len(before)} of 4 episode(s) already finished" in done.stderr
    after = read_results(out)
    assert [r["key"] for r in after[:len(before)]] == [r["key"] for r in before]
    assert after[:len(before)] == before  # finished lines untouched (same pid and finish time: not recomputed)
    assert sorted(r["key"] for r in after) == [f"pose-{i:03d}" for i in range(4)]  # nothing lost, nothing twice
    assert results.read_text().endswith("\n") and "pose-0\n" not in results.read_text()


@pytest.mark.slow
def test_ray_gives_the_same_results_as_the_pool(tmp_path):
    # segmentation: renders + single-threaded torch are bitwise reproducible; Open3D's
    # RANSAC/ICP differ run to run in the last bits even seeded, so ICP results agree to ~0.05 mm only
    pytest.importorskip("ray")
    pool = run_sweep("segmentation", tmp_path / "pool", episodes=1, workers=1, tiny=True)
    ray = run_sweep("segmentation", tmp_path / "ray", episodes=1, workers=1, tiny=True, ray_address="local")
    assert pool["failed"] == ray["failed"] == 0 and pool["ran"] == ray["ran"] == 2
    a = {r["key"]: _strip_timing(r["result"]) for r in read_results(tmp_path / "pool")}
    b = {r["key"]: _strip_timing(r["result"]) for r in read_results(tmp_path / "ray")}
    assert a == b and len(a) == 2
    assert {r["pid"] for r in read_results(tmp_path / "ray")}.isdisjoint({os.getpid()})  # ran in Ray workers
