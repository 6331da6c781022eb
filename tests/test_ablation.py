"""Ablations: the switches are task settings (the paper's global Dice trigger among them),
and `russ-sim sweep --set/--grid` runs arms on the same seeds with a paired report."""

import numpy as np
import pytest

from russ_sim.config import FIELD_NAMES, RULES, ConfigError, TaskConfig
from russ_sim.experiments import read_results, run_sweep
from russ_sim.experiments.ablation import make_arms, parse_grid, parse_set, parse_vary, split_values
from russ_sim.experiments.paper import ABLATION_SWITCHES
from russ_sim.experiments.report import paired
from russ_sim.experiments.sweep import MANIFEST, RESULTS, _check_manifest
from russ_sim.perception import MotionTrigger
from russ_sim.policy.motion_aware import trigger_config


def _shift_along(mode: str) -> list:
    """Trigger checks of an arm-shaped mask that is still for 4 frames, then shifted 10 px
    along its long axis (the move Eq. 6 on the whole mask is least sensitive to)."""
    tc = trigger_config(TaskConfig(trigger_mode=mode), 0.01)
    arm = np.zeros((120, 400), bool)
    arm[50:70, 20:380] = True
    moved = np.roll(arm, 10, axis=1)
    trig = MotionTrigger(lambda rgb: None, tc)
    frames = [arm] * (tc.lag_frames + tc.average_frames + 1) + [moved] * (tc.lag_frames + 2)
    return [trig.update_masks(m, None) for m in frames]


def test_trigger_mode_global_is_the_papers_whole_mask_rule():
    seg = trigger_config(TaskConfig(), 0.01)
    plain = trigger_config(TaskConfig(trigger_mode="global"), 0.01)
    assert seg.mode == "segments" and seg.average_frames == 3  # 0.1 s at 33 fps
    assert plain.mode == "global" and plain.average_frames == 1
    assert (plain.threshold, plain.lag_frames) == (seg.threshold, seg.lag_frames)
    # whole mask: a 10 px shift of a 360 px arm keeps C_d = 1 - 10/360 > 0.95: no stop;
    # per slice: the end slices see the whole shift and the trigger stops the robot
    g, s = _shift_along("global"), _shift_along("segments")
    assert min(c.dice for c in g if np.isfinite(c.dice)) == pytest.approx(1 - 10 / 360, abs=1e-6)
    assert not any(c.triggered for c in g)
    assert any(c.triggered for c in s)
    with pytest.raises(ConfigError, match=r"trigger_mode='paper' is not valid: must be one of \('segments', 'global'\)"):
        TaskConfig(trigger_mode="paper")


# --- --set / --grid: parsing and validation ---------------------------------------------------


def test_grid_values_are_parsed_by_the_settings_layer():
    assert split_values("[9, 14],[10, 15]") == ["[9, 14]", "[10, 15]"]
    assert split_values("'a,b',c") == ["'a,b'", "c"]
    grid = parse_grid("motion", ["move_window_s=[9, 14],[10, 15]", "mask_backend=learned,threshold",
                                 "dice_threshold=9e-1,0.95", "oracle_transform=true,false"])
    assert grid == {"move_window_s": [[9, 14], [10, 15]], "mask_backend": ["learned", "threshold"],
                    "dice_threshold": [0.9, 0.95], "oracle_transform": [True, False]}
    settings, g, arms = make_arms("motion", parse_set("motion", ["registration_frames=3"]), grid, tiny=True)
    assert settings == {"registration_frames": 3}
    assert len(arms) == 2 * 2 * 2 * 2 and len({a["label"] for a in arms}) == 16
    first = arms[0]
    assert first["label"] == "move_window_s=[9.0,14.0],mask_backend=learned,dice_threshold=0.9,oracle_transform=true"
    assert first["settings"] == {"registration_frames": 3, **first["arm"]}
    assert make_arms("segmentation", {"images": 3}, None, tiny=True)[2] == [
        {"label": "", "arm": {}, "settings": {"images": 3}}]


def test_one_at_a_time_arms_differ_from_the_reference_in_one_setting():
    vary = parse_vary("motion", ["depth_bias_mm=0", "rgb_extrinsic_deg=0", "depth_incidence=false", "depth_bias_mm=6"])
    settings, grid, arms = make_arms("motion", {"error_profile": "realistic"}, None, tiny=True, vary=vary)
    assert settings == {"error_profile": "realistic"} and grid == {}
    assert [a["label"] for a in arms] == ["", "depth_bias_mm=0.0", "rgb_extrinsic_deg=0.0", "depth_incidence=false",
                                          "depth_bias_mm=6.0"]
    assert arms[0]["settings"] == settings and arms[0]["arm"] == {}
    assert arms[3]["settings"] == {"error_profile": "realistic", "depth_incidence": False}
    # an arm may override a --set value; it must differ from the reference
    _, _, arms = make_arms("motion", {"dice_threshold": 0.95}, None, tiny=True, vary=[{"dice_threshold": 0.9}])
    assert arms[1]["settings"] == {"dice_threshold": 0.9}


@pytest.mark.parametrize("sets, grid, vary, match", [
    ([], ["dice_threshold=0.9,0.95"], ["mask_backend=threshold"], r"--grid and --arm make arms in two ways"),
    (["dice_threshold=0.9"], [], ["dice_threshold=0.9"], r"--arm dice_threshold=0.9 is the reference arm's own value"),
    ([], [], ["mask_backend=learned"], r"--arm mask_backend=learned is the reference arm's own value"),
    ([], [], ["dice_threshold=0.9", "dice_threshold=0.90"], r"--arm dice_threshold=0.9 given twice"),
    ([], [], ["dice_threshold=2"], r"^dice_threshold=2.0 is not valid: must be in \(0, 1\)"),
    ([], [], ["move_case=2"], r"^move_case is set per episode by the motion experiment"),
    ([], [], ["dice_threshold"], r"--arm takes KEY=VALUE, got 'dice_threshold'"),
])
def test_bad_one_at_a_time_arms_fail_before_any_episode(tmp_path, sets, grid, vary, match):
    out = tmp_path / "sweep"
    with pytest.raises(ConfigError, match=match):
        run_sweep("motion", out, episodes=1, workers=1, tiny=True, settings=parse_set("motion", sets),
                  grid=parse_grid("motion", grid), vary=parse_vary("motion", vary))
    assert not out.exists()


@pytest.mark.parametrize("experiment, sets, grid, match", [
    ("motion", ["dice_threshold=1.2"], [], r"^dice_threshold=1.2 is not valid: must be in \(0, 1\)"),
    ("motion", [], ["mask_backend=learned,unet"], r"^mask_backend='unet' is not valid: must be one of \('learned', 'threshold', 'oracle'\)"),
    ("stitching", [], ["fine_adjustment=true,maybe"], r"^fine_adjustment='maybe' is not valid: must be true or false"),
    ("stitching", [], ["fine_adjustment=true,true"], r"--grid fine_adjustment: value true given twice"),
    ("stitching", [], ["dice_threshold=0.9,"], r"--grid dice_threshold=.*an empty value"),
    ("motion", ["scan_force_n=30"], [], r"^scan_force_n=30.0 is not valid: must be in \[0, max_force_n=20\] N"),
    ("motion", [], ["move_case=1,2"], r"^move_case is set per episode by the motion experiment"),
    ("motion", [], ["dice_threshold=0.9"], r"--grid dice_threshold: needs two or more values .* --set dice_threshold=VALUE"),
    ("confidence", ["confidence_correction=false"], [], r"^confidence_correction is set per episode"),
    ("motion", ["no_such_key=1"], [], r"^motion has no setting 'no_such_key' \(TaskConfig fields; valid: moves, "),
    ("icp-crop", ["dice_threshold=0.9"], [], r"^icp-crop has no setting 'dice_threshold' .*valid: registration_frames, error_profile, depth_bias_mm, "
     r"depth_incidence, depth_flying_pixels, depth_multipath_mm, rgb_extrinsic_deg, rgb_exposure_ms, device_seed\)"),
    ("segmentation", ["images=0"], [], r"^images=0 is not valid: must be >= 1"),
    ("motion", ["dice_threshold=0.9"], ["dice_threshold=0.9,0.95"], r"dice_threshold is in both --set and --grid"),
    ("motion", ["dice_threshold"], [], r"--set takes KEY=VALUE, got 'dice_threshold'"),
])
def test_bad_settings_fail_before_any_episode(tmp_path, experiment, sets, grid, match):
    out = tmp_path / "sweep"
    with pytest.raises(ConfigError, match=match):
        run_sweep(experiment, out, episodes=1, workers=1, tiny=True,
                  settings=parse_set(experiment, sets), grid=parse_grid(experiment, grid))
    assert not out.exists()  # nothing written, no episode run


def test_bad_grid_on_the_command_line_writes_nothing(tmp_path, capsys):
    from russ_sim.cli import main

    out = tmp_path / "sweep"
    with pytest.raises(SystemExit, match=r"russ-sim sweep: dice_lag_frames=0 is not valid: must be >= 1 camera frames"):
        main(["sweep", "motion", "--tiny", "--grid", "dice_lag_frames=0,6", "--out", str(out)])
    assert not out.exists()


def test_list_names_the_ablation_switches(capsys):
    from russ_sim.cli import main

    assert set(ABLATION_SWITCHES) <= set(FIELD_NAMES) and set(ABLATION_SWITCHES) <= set(RULES)
    assert main(["sweep", "--list"]) == 0
    out = capsys.readouterr().out
    for key in ABLATION_SWITCHES:
        assert f"\n  {key} " in out
    assert "trigger_mode" in out and "one of ('segments', 'global')" in out


def test_a_resume_with_other_settings_is_refused(tmp_path):
    settings, grid, _ = make_arms("motion", {}, {"dice_threshold": [0.9, 0.95]}, tiny=True)
    _check_manifest(tmp_path, "motion", True, settings, grid)
    _check_manifest(tmp_path, "motion", True, settings, grid)  # the same sweep resumes
    for other in ({"grid": {"dice_threshold": [0.9, 0.97]}}, {"grid": {}}, {"settings": {"mask_backend": "oracle"}}):
        with pytest.raises(ValueError, match=r"holds a different sweep \((grid|settings): .* there, .* asked\)"):
            run_sweep("motion", tmp_path, episodes=1, workers=1, tiny=True,
                      **{"settings": settings, "grid": grid, **other})
    assert not (tmp_path / RESULTS).exists()


def test_a_manifest_without_settings_still_resumes(tmp_path):
    (tmp_path / MANIFEST).write_text('{"experiment": "motion", "tiny": true}')
    _check_manifest(tmp_path, "motion", True)
    with pytest.raises(ValueError, match="different sweep"):
        _check_manifest(tmp_path, "motion", True, {}, {"dice_threshold": [0.9, 0.95]})


def test_paired_statistics_against_known_values():
    ref = {f"s{i}": {"gap": float(i), "same": 1.0} for i in range(6)}
    arm = {f"s{i}": {"gap": float(i) + 0.5 + 0.1 * i, "same": 1.0} for i in range(6)}
    arm["s5"]["gap"] = None  # not measured in this episode: the pair is left out
    res = paired(ref, arm)
    g = res["gap"]
    assert g["episodes"] == ["s0", "s1", "s2", "s3", "s4"]
    assert g["diff"] == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9])
    assert g["p"] == pytest.approx(2 / 2 ** 5)  # exact two-sided signed-rank: every difference positive
    assert res["same"]["p"] is None and not res["same"]["diff"].any()


# --- end to end --------------------------------------------------------------------------------
def _ablation_checks(out, experiment, arm_key, values, seeds_per_arm):
    rows = read_results(out)
    assert all(r["status"] == "ok" for r in rows), [r.get("error") for r in rows]
    by_arm = {}
    for r in rows:
        assert r["key"].split("/")[0] == f"{arm_key}={str(r['arm'][arm_key]).lower()}"
        assert r["settings"][arm_key] == r["arm"][arm_key] == r["config"][arm_key]  # findable by name
        by_arm.setdefault(r["arm"][arm_key], []).append((r["key"].split("/", 1)[1], r["seed"]))
    assert sorted(by_arm) == sorted(values)
    pairs = [sorted(v) for v in by_arm.values()]
    assert pairs[0] == pairs[1] and len(pairs[0]) == seeds_per_arm  # the same episodes, the same seeds
    report = (out / "report.md").read_text()
    assert f"Ablation `{experiment}`, 2 arms" in report and "## Paired comparison" in report
    for k, v in enumerate(values):
        assert f"`{arm_key}={str(v).lower()}` | {seeds_per_arm}/{seeds_per_arm} |" in report
        assert (out / "arms" / f"arm-{k}" / "report.md").exists()
    assert "Wilcoxon" in report and (out / "ablation.png").stat().st_size > 5000
    return rows, report


@pytest.mark.slow
def test_two_arm_registration_ablation_end_to_end(tmp_path):
    out = tmp_path / "icp"
    r = run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, grid={"registration_frames": [1, 5]})
    assert r == {"ran": 4, "skipped": 0, "failed": 0, "report": out / "report.md", "arms": 2}
    rows, report = _ablation_checks(out, "icp-convergence", "registration_frames", [1, 5], 2)
    # one averaged depth frame is noisier: a higher ICP residual on every seed
    res = {(r["arm"]["registration_frames"], r["seed"]): r["result"]["rmse_mm"] for r in rows}
    assert all(res[1, s] > res[5, s] for s in {r["seed"] for r in rows})
    line = next(x for x in report.splitlines() if x.startswith("| final ICP residual (mm) | `registration_frames=5` |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2] == "2" and cells[6] == "0 / 2" and float(cells[7]) == pytest.approx(0.5)  # exact: 2 / 2^2
    again = run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, grid={"registration_frames": [1, 5]})
    assert again["ran"] == 0 and again["skipped"] == 4
    with pytest.raises(ValueError, match="holds a different sweep"):
        run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, grid={"registration_frames": [1, 3]})


@pytest.mark.slow
def test_one_at_a_time_sweep_pairs_each_arm_with_the_reference(tmp_path):
    out = tmp_path / "icp"
    vary = [{"registration_frames": 1}]
    r = run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, settings={"registration_frames": 5},
                  vary=vary)
    assert r == {"ran": 4, "skipped": 0, "failed": 0, "report": out / "report.md", "arms": 2}
    rows = read_results(out)
    ref = {r["seed"]: r["result"]["rmse_mm"] for r in rows if r["arm"] == {}}
    one = {r["seed"]: r["result"]["rmse_mm"] for r in rows if r["arm"] == {"registration_frames": 1}}
    assert sorted(ref) == sorted(one) and len(ref) == 2
    assert all(r["key"].startswith("registration_frames=1/") for r in rows if r["arm"])
    assert all(one[s] > ref[s] for s in ref)  # one depth frame is noisier than five averaged
    report = r["report"].read_text()
    assert "| 0 (reference) | `reference (--set only)` | 2/2 |" in report
    line = next(x for x in report.splitlines() if x.startswith("| final ICP residual (mm) | `registration_frames=1` |"))
    assert line.split("|")[3].strip() == "2" and line.split("|")[7].strip() == "2 / 0"
    assert run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, settings={"registration_frames": 5},
                     vary=vary)["skipped"] == 4
    with pytest.raises(ValueError, match="holds a different sweep"):
        run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, settings={"registration_frames": 5},
                  vary=[{"registration_frames": 3}])
    with pytest.raises(ValueError, match="holds a different sweep"):
        run_sweep("icp-convergence", out, episodes=2, workers=1, tiny=True, settings={"registration_frames": 5})


@pytest.mark.slow
def test_two_arm_dice_threshold_ablation_on_motion(tmp_path):
    out = tmp_path / "motion"
    r = run_sweep("motion", out, episodes=1, workers=1, tiny=True, grid={"dice_threshold": [0.9, 0.95]})
    assert r["failed"] == 0 and r["ran"] == 4
    rows, report = _ablation_checks(out, "motion", "dice_threshold", [0.9, 0.95], 2)
    assert all(r["result"]["moves_detected"] == 1 for r in rows)
    assert "| e_mc, marker (mm) | `dice_threshold=0.95` | 2 |" in report
    assert "| detection delay (s) | `dice_threshold=0.95` | 2 |" in report


def test_run_summary_prints_vessel_in_view(capsys):
    import json
    from pathlib import Path

    from russ_sim.episode import print_summary

    golden = json.loads((Path(__file__).parent / "golden" / "episode.json").read_text())["summary"]
    timing = {"wall_time_s": 10.0, "real_time_factor": 1.5, "compute_threads": 1, "vessel_masks_wall_s": 0.5}
    print_summary({**golden, **timing})
    line = next(x for x in capsys.readouterr().out.splitlines() if "vessel fully in view" in x)
    assert line.split()[-1] == f"{golden['vessel_in_view_fraction']:.3f}"


def _icp_row(key: str, seed: int, arm: dict, rmse: float, trans: float) -> dict:
    result = {"success": True, "rmse_mm": rmse, "rmse_history_mm": [2.0, rmse], "icp_iterations": 2,
              "points_ct": 1379, "points_camera": 900, "rot_err_deg": 0.1, "trans_err_mm": trans,
              "artery_err_mean_mm": 0.2, "artery_err_max_mm": 0.3, "time_ms": 5.0}
    return {"experiment": "icp-convergence", "key": key, "seed": seed, "params": {}, "arm": arm, "settings": arm,
            "tiny": True, "version": "test", "status": "ok", "result": result, "config": {}, "wall_s": 1.0}


def test_paired_report_from_known_rows(tmp_path):
    """The report of a 2-arm sweep from rows whose values are known: the differences, the
    higher / lower counts and the exact Wilcoxon p of 6 pairs, each arm's own report."""
    import json

    from russ_sim.experiments.report import write_report

    _, _, arms = make_arms("icp-convergence", {}, {"registration_frames": [1, 5]}, tiny=True)
    rows, keys = [], {a["label"]: [] for a in arms}
    for i in range(6):
        for a, rmse, trans in ((arms[0], 1.0 + i, 0.5), (arms[1], 0.5 + i, 0.5 + 0.1 * (i % 2))):
            key = f"{a['label']}/pose-{i:03d}"
            keys[a["label"]].append(key)
            rows.append(_icp_row(key, 2300 + i, a["arm"], rmse, trans))
    (tmp_path / RESULTS).write_text("".join(json.dumps(r) + "\n" for r in rows))
    write_report(tmp_path, "icp-convergence", [k for a in arms for k in keys[a["label"]]],
                 arms=[{**a, "keys": keys[a["label"]]} for a in arms])
    report = (tmp_path / "report.md").read_text()

    def cells(metric):
        line = next(x for x in report.splitlines() if x.startswith(f"| {metric} | `registration_frames=5` |"))
        return [c.strip() for c in line.strip("|").split("|")]

    c = cells("final ICP residual (mm)")  # every pair 0.5 mm lower
    assert c[2:] == ["6", "3.500 ± 1.871", "3.000 ± 1.871", "-0.500 ± 0.000", "0 / 6", f"{2 / 2 ** 6:.3f}"]
    c = cells("true translation error (mm)")  # 3 pairs equal (left out by the rank test), 3 higher
    assert c[6] == "3 / 0" and float(c[7]) == pytest.approx(2 / 2 ** 3, abs=1e-3)
    assert cells("true rotation error (deg)")[7] == "—"  # every difference 0
    for k in (0, 1):
        sub = (tmp_path / "arms" / f"arm-{k}" / "report.md").read_text()
        assert "6 of 6 episodes finished" in sub and f"`{arms[k]['label']}`" in sub
        assert (tmp_path / "arms" / f"arm-{k}" / "icp_convergence.png").exists()
    assert (tmp_path / "ablation.png").exists()
