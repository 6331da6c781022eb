"""End-to-end episodes: the MotionAwarePolicy on the env with seeded random phantom moves
(both cases of the paper), against ground truth. Short sweeps and the `fast_scan` preset
(lower sensor rates) keep each episode under a minute of wall time."""

import numpy as np
import pytest

from russ_sim.episode import GROUND_TRUTH_INFO, policy_info, run_episode
from russ_sim.config import load_task
from russ_sim.transforms import quat_to_mat


class GroundTruthGuard(dict):
    """An info dict that fails the test if the policy reads a ground-truth key."""

    def __getitem__(self, key):
        if key in GROUND_TRUTH_INFO:
            raise AssertionError(f"the policy read ground truth info[{key!r}]")
        return super().__getitem__(key)

    def get(self, key, default=None):
        if key in GROUND_TRUTH_INFO:
            raise AssertionError(f"the policy read ground truth info[{key!r}]")
        return super().get(key, default)


FINE_FLOOR_MM = 0.2  # two frames' vessel centroids, each off by up to ~0.1 mm (see below)


def _config(case, **kw):
    base = dict(move_case=case, sweep_start_m=0.12, sweep_length_m=0.10, move_window_s=(10.0, 11.5),
                episode_s=60.0)
    base.update(kw)
    return load_task("fast_scan", **base)


def test_policy_info_hides_every_ground_truth_key():
    info = {k: 1 for k in GROUND_TRUTH_INFO} | {"sim_time": 0.0, "camera_still": None}
    kept = policy_info(info, load_task("fast_scan"))
    assert set(kept) == {"sim_time", "camera_still"}


@pytest.mark.slow
@pytest.mark.parametrize("seed, case", [(0, 1), (1, 1), (2, 2), (3, 2), (5, 2)])  # 5: a false stop in contact
def test_episode_with_a_random_move(seed, case, monkeypatch):
    import russ_sim.episode.runner as ep

    monkeypatch.setattr(ep, "policy_info", lambda info, config: GroundTruthGuard(policy_info(info, config)))
    res = run_episode(seed=seed, config=_config(case), progress=False, record=False)
    s = res.summary
    assert s["moves_applied"] == 1 and s["moves_detected"] == 1, s["events"]
    # a false stop may happen (the robot in contact occludes the arm); re-registration must
    # then find no move, and the policy must recognise it and carry on
    alarms = [e for e in s["events"] if e["kind"] == "false_alarm"]
    assert s["false_stops"] <= 1 and len(alarms) == s["false_stops"], s["events"]
    assert s["detection_delay_s"][0] < 0.5
    assert all(s["resumed"]) and len(s["resumed"]) == 1 + s["false_stops"] and s["sweep_complete"], s["events"]
    assert s["e_mc_true_mm"][0] < 10.0
    if s["e_mc_mm"][0] is not None:  # case 2: the robot in contact may hide the marker
        assert abs(s["e_mc_mm"][0] - s["e_mc_true_mm"][0]) < 1.0
    assert s["coverage"] >= 0.95
    # The move is compensated at the junction: the fine adjustment (Eq. 8–9) below the
    # registration alone, below no compensation. The fine adjustment reads one frame's
    # vessel centroid each side of the junction (the vessel drifts across the image from
    # frame to frame: averaging neighbours made it 4–20× worse, measured), so its own floor
    # is the error of those two centroids: p90 0.09 mm per frame (`russ-sim eval-bmode`),
    # so up to ~0.2 mm between two frames (the ideal-profile stitching sweep: fine
    # 0.08 ± 0.04 mm, max 0.15 mm). Where registration alone already leaves less than
    # FINE_FLOOR_MM, fine only has to stay under the floor.
    g = s["stitch_gap_mm"]
    assert g["registration"] < g["none"], g
    assert g["fine"] < max(g["registration"], FINE_FLOOR_MM), g
    assert g["registration"] < 0.05 * g["none"] and g["registration"] < 1.0, g
    assert not s["safety_stop"] and s["force_max_N"] < res.policy.config.safety_force_n
    # The probe resumed where it stopped, on the phantom: the last frame before the move and
    # the first after it (a false alarm may leave a sweep without frames between them) image
    # the same place of the arm (true poses, phantom frame).
    frames, log = res.policy.frames, res.log
    moving = log["time"][log["moving"]]
    last = [f for f in frames if f.time < moving[0]][-1]
    first = [f for f in frames if f.time > moving[-1]][0]

    def in_phantom(f):
        pose = log["phantom"][int(np.argmin(np.abs(log["time"] - f.time)))]
        return quat_to_mat(pose[3:]).T @ (f.T_base_probe[:3, 3] - pose[:3])

    assert np.linalg.norm(in_phantom(first) - in_phantom(last)) < 0.003


@pytest.mark.slow
@pytest.mark.parametrize("case", [1, 2])
def test_a_move_during_the_descent_stops_and_the_sweep_starts_on_the_moved_arm(case):
    """The arm moves while the probe lands, before any frame is taken: Eq. 6 watches the
    descent too, so the robot stops, re-registers and starts the sweep at the path's start
    carried by T_mc, the same place of the arm (true poses, phantom frame)."""
    cfg = _config(case, sweep_length_m=0.03, move_window_s=(6.95, 7.0), episode_s=40.0)
    res = run_episode(seed=case - 1, config=cfg, progress=False, record=False)
    s, log = res.summary, res.log
    stops = [e for e in s["events"] if e["kind"] == "motion_detected"]
    scans = [e["t"] for e in s["events"] if e["kind"] == "scan"]
    assert len(stops) == 1 and stops[0]["phase"] == "descend" and stops[0]["t"] < scans[0], s["events"]
    assert s["moves_detected"] == 1 and s["resumed"] == [True] and s["sweep_complete"], s["events"]
    assert s["e_mc_true_mm"][0] < 10.0 and s["coverage"] >= 0.9
    moving = log["time"][log["moving"]]
    assert all(f.time > moving[-1] for f in res.policy.frames), "no frame of the moving arm is kept"

    def in_phantom(p, t, direction=False):
        pose = log["phantom"][int(np.argmin(np.abs(log["time"] - t)))]
        return quat_to_mat(pose[3:]).T @ (p if direction else p - pose[:3])

    # the path's start as planned before the move (the plan carried back by T_mc), and the
    # first frame, both on the arm; compared across the skin (the probe presses in along n)
    T_mc, tr = res.policy.T_mc_list[0], res.policy.trajectory
    start = T_mc[:3, :3].T @ (tr.positions[0] - T_mc[:3, 3])
    n = in_phantom(T_mc[:3, :3].T @ tr.normals[0], 0.0, direction=True)
    first = res.policy.frames[0]
    d = in_phantom(first.T_base_probe[:3, 3], first.time) - in_phantom(start, 0.0)
    assert np.linalg.norm(d - (d @ n) * n) < 0.002, d


@pytest.mark.slow
def test_confidence_correction_keeps_the_vessel_in_view():
    """Ablation (paper Fig. 10): a plan tilted 22° in-plane lifts one edge of the probe; the
    Eq. 4–5 correction turns it back, so the vessel is fully in view for longer."""
    fractions = {}
    for corr in (False, True):
        cfg = load_task("fast_scan", moves=0, confidence_correction=corr, sweep_start_m=0.05, sweep_length_m=0.12,
                        plan_tilt_error_deg=22.0)
        s = run_episode(seed=0, config=cfg, progress=False, record=False).summary
        assert s["sweep_complete"]
        fractions[corr] = s["vessel_in_view_fraction"]
        assert (s["confidence_corrections"] > 0) == corr
    assert fractions[True] > fractions[False], fractions


class _BandSegmenter:
    """Arm masks of a fixed band, or of one jumping sideways at random every frame (an arm
    the monitor never sees still)."""

    def __init__(self, jumping: bool) -> None:
        self.jumping = jumping
        self.rng = np.random.default_rng(0)

    def masks(self, rgb):
        from russ_sim.perception.segmenter import SegmentationMasks

        shift = int(self.rng.integers(0, 60)) if self.jumping else 0
        arm = np.zeros(rgb.shape[:2], bool)
        arm[150:230, 100 + shift:400 + shift] = True
        return SegmentationMasks(arm, None)


@pytest.mark.parametrize("jumping", [False, True])
def test_wait_still_ends_when_the_arm_is_still_or_after_the_timeout(jumping):
    """The stopped robot waits for a still arm (STILL_S of scores above T_dice) and
    re-registers then; if the monitor never settles it re-registers after STILL_TIMEOUT_S
    and says so, instead of holding the robot for the rest of the episode."""
    from russ_sim.policy import MotionAwarePolicy
    from russ_sim.policy.motion_aware import STILL_S, STILL_TIMEOUT_S, Phase

    cfg = load_task("fast_scan", move_case=2, confidence_correction=False)
    policy = MotionAwarePolicy(cfg, np.eye(3), np.eye(4), _BandSegmenter(jumping))
    t0, dt = 20.0, 0.01
    policy.phase, policy._phase_t = Phase.WAIT_STILL, t0
    pose = np.array([0.5, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    obs = {"probe_pose": pose, "wrench": np.zeros(6), "rgb": np.zeros((384, 512, 3), np.uint8),
           "depth": np.zeros((384, 512), np.float32)}
    t = t0
    while policy.phase is Phase.WAIT_STILL and t < t0 + 2 * STILL_TIMEOUT_S:
        t = round(t + dt, 6)
        policy.act({**obs, "time": np.array([t])}, {})
    assert policy.phase is Phase.REREGISTER
    timeouts = [e for e in policy.events if e.kind == "still_timeout"]
    if jumping:
        assert t == pytest.approx(t0 + STILL_TIMEOUT_S, abs=0.1) and len(timeouts) == 1
    else:  # the history of Eq. 6 (j + averaged frames) fills, then STILL_S of still scores
        history_s = (cfg.dice_lag_frames + 3) * cfg.camera_every * dt
        assert STILL_S <= t - t0 <= STILL_S + history_s + 0.2 and not timeouts


@pytest.mark.parametrize("fails", [1, 5])
def test_doubtful_reregistration_is_recaptured_then_the_sweep_ends_named(fails, monkeypatch):
    """A re-registration that fails on what fresh depth may change (here: ambiguous along
    the arm's axis) is retried on newly averaged frames, up to MAX_RECAPTURES times; past
    that the sweep ends with the failure named, never resumed on the doubtful transform."""
    import russ_sim.registration as reg
    from russ_sim.policy import MotionAwarePolicy
    from russ_sim.policy.motion_aware import MAX_RECAPTURES, Phase
    from russ_sim.registration.align import RegistrationResult

    calls = []

    def fake_reregister(cloud, T_base_ct, template):
        calls.append(len(calls))
        ok = len(calls) > fails
        result = RegistrationResult(np.eye(4), 4e-4, 0.97, ok, np.zeros(1), "" if ok else "slides 40 mm",
                                    None if ok else "ambiguous-axis")
        return reg.MotionEstimate(np.eye(4), np.eye(4), result, False)

    monkeypatch.setattr(reg, "reregister", fake_reregister)
    cfg = load_task("fast_scan", move_case=1, confidence_correction=False)
    policy = MotionAwarePolicy(cfg, np.eye(3), np.eye(4), _BandSegmenter(False))
    policy.T_base_ct = np.eye(4)
    from russ_sim.registration.clouds import CameraCloud

    cloud = CameraCloud(np.zeros((10, 3)), np.array([0.0, 0.0, 1.0, 0.0]), 10, np.zeros(3))
    monkeypatch.setattr(policy, "_cloud", lambda obs, info: cloud)
    policy._break_pose = np.eye(4)
    t, dt = 30.0, 0.01
    policy._enter(Phase.REREGISTER, t)
    obs = {"probe_pose": np.array([0.5, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]), "wrench": np.zeros(6),
           "rgb": np.zeros((384, 512, 3), np.uint8), "depth": np.zeros((384, 512), np.float32)}
    while policy.phase is Phase.REREGISTER and policy._pending_T_mc is None and t < 40.0:
        t = round(t + dt, 6)
        policy.act({**obs, "time": np.array([t])}, {})
    kinds = [e.kind for e in policy.events]
    retries = kinds.count("reregister_retry")
    if fails <= MAX_RECAPTURES:
        assert retries == fails and "reregistered" in kinds and policy._pending_T_mc is not None
    else:
        assert retries == MAX_RECAPTURES and len(calls) == MAX_RECAPTURES + 1
        assert policy.phase is Phase.FINISH and policy.resumed == [False]
        assert "ambiguous-axis" in policy.failure
    # every attempt averaged fresh frames: registration_frames camera frames apart
    gaps = np.diff([e.time for e in policy.events if e.kind in ("reregister_retry", "reregistered", "reregister_failed")])
    assert np.all(gaps >= (cfg.registration_frames - 1) * cfg.camera_every * dt - 1e-9)


@pytest.mark.slow
def test_a_flexion_move_is_detected_and_compensated_part_wise(monkeypatch):
    """The elbow flexes (10–30°) while the probe scans towards it; the part-wise pipeline
    stops, registers the upper arm and the forearm each, bends the rest of the path over
    the elbow and completes the sweep; the artery's TRE along that path is under 2 mm on
    both parts, where no rigid transform gets the forearm under 2 mm."""
    import russ_sim.episode.runner as ep

    monkeypatch.setattr(ep, "policy_info", lambda info, config: GroundTruthGuard(policy_info(info, config)))
    res = run_episode(seed=0, config=_config(1, move_kind="flexion", motion_model="parts", sweep_start_m=0.18),
                      progress=False, record=False)
    s = res.summary
    assert s["moves_applied"] == 1 and s["moves_detected"] == 1, s["events"]
    reg = next(e for e in s["events"] if e["kind"] == "reregistered")
    true_flexion = float(res.log["articulation"][-1][0])
    assert all(s["resumed"]) and s["sweep_complete"] and not s["safety_stop"], s["events"]
    tre = s["path_tre_mm"][0]
    assert tre["accepted"] and tre["mean"] < 2.0 and tre["forearm"] < 2.0, tre
    assert tre["rigid_floor_max"] > 2.0, tre  # the bend is one no rigid registration could follow
    assert s["coverage"] > 0.9
    assert 10.0 <= true_flexion <= 30.0 and abs(reg["flexion_deg"] - true_flexion) < 2.0, (reg, true_flexion)
