"""The Gymnasium env: API conformance, determinism, phantom moves, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from russ_sim.transforms import quat_to_rotvec

IDS = ["russ_sim/MotionAwareScan-v0", "russ_sim/StaticScan-v0"]


def _hold_action(obs, force=0.0):
    pose = obs["probe_pose"]
    return np.concatenate([pose[:3], quat_to_rotvec(pose[3:]), [force]])


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_same_seed_same_episode_with_a_move():
    kw = dict(move_window_s=(0.05, 0.05), move_duration_s=(0.3, 0.3), observe_rgb=True)
    runs = []
    for _ in range(2):
        env = gym.make("russ_sim/MotionAwareScan-v0", **kw)
        obs, _ = env.reset(seed=7)
        a = _hold_action(obs)
        trace = [obs]
        for _ in range(45):
            obs, _, _, _, info = env.step(a)
            trace.append(obs)
        runs.append((trace, info["phantom_pose"]))
        env.close()
    (t1, p1), (t2, p2) = runs
    for o1, o2 in zip(t1, t2):
        for k in o1:
            assert np.array_equal(o1[k], o2[k]), k
    assert np.array_equal(p1, p2)
    # and a different seed gives a different move
    env = gym.make("russ_sim/MotionAwareScan-v0", **kw)
    env.reset(seed=8)
    for _ in range(45):
        _, _, _, _, info = env.step(a)
    assert not np.allclose(info["phantom_pose"], p1)
    env.close()


def test_move_is_smooth_bounded_and_carries_the_marker():
    env = gym.make("russ_sim/MotionAwareScan-v0", move_window_s=(0.02, 0.02), move_duration_s=(1.0, 1.0),
                   observe_rgb=False, observe_depth=False, observe_bmode=False)
    obs, info = env.reset(seed=3)
    u = env.unwrapped
    mv = u._moves[0]
    m, d = u.model, u.data
    aruco = m.body("aruco").id
    offset0 = d.xpos[aruco] - d.xpos[m.body("phantom").id]
    a = _hold_action(obs)
    positions, moving = [], []
    for _ in range(120):
        obs, _, _, _, info = env.step(a)
        positions.append(info["phantom_pose"][:3].copy())
        moving.append(info["phantom_moving"])
    positions = np.array(positions)
    assert info["moves_applied"] == 1 and not info["phantom_moving"] and any(moving)
    assert np.allclose(positions[-1][:2], [mv.after.x, mv.after.y], atol=1e-9)
    shift = np.hypot(mv.after.x - mv.before.x, mv.after.y - mv.before.y)
    assert abs(mv.after.x - mv.before.x) <= 0.055 and abs(mv.after.y - mv.before.y) <= 0.070
    assert abs(mv.after.yaw - mv.before.yaw) <= np.radians(80)
    # minimum-jerk: peak speed 1.875 × the mean, no jumps between control periods
    step_len = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert step_len.max() <= 1.9 * shift * u.control_dt / mv.duration_s + 1e-9
    # the marker board moved rigidly with the arm
    R = d.xmat[m.body("phantom").id].reshape(3, 3)
    R0 = np.array([[np.cos(mv.before.yaw), -np.sin(mv.before.yaw), 0], [np.sin(mv.before.yaw), np.cos(mv.before.yaw), 0], [0, 0, 1]])
    assert np.allclose(d.xpos[aruco] - d.xpos[m.body("phantom").id], R @ R0.T @ offset0, atol=1e-9)
    env.close()


def test_bad_input_is_refused_with_clear_errors():
    with pytest.raises(ValueError, match="valid keys"):
        gym.make("russ_sim/StaticScan-v0", not_a_field=1)
    with pytest.raises(ValueError, match="action_mode"):
        gym.make("russ_sim/StaticScan-v0", action_mode="joint")
    env = gym.make("russ_sim/StaticScan-v0", observe_rgb=False, observe_depth=False)
    with pytest.raises((RuntimeError, gym.error.ResetNeeded)):
        env.step(np.zeros(7))
    obs, _ = env.reset(seed=0)
    a = _hold_action(obs)
    bad = a.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    far = a.copy()
    far[6] = 1e3  # force above max_force_n
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(far)
    env.close()


def test_safety_stop_ends_the_episode_and_step_after_it_raises():
    # the desired force may not exceed the safety limit (config), so both are low here
    env = gym.make("russ_sim/StaticScan-v0", safety_force_n=2.0, max_force_n=2.0, scan_force_n=2.0,
                   observe_rgb=False, observe_depth=False)
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    # Press the probe onto the arm (down through the skin point under it) with 5 N.
    from russ_sim.phantom.pose import phantom_pose, skin_point
    from russ_sim.planning.orientation import probe_down_quat
    from russ_sim.phantom import ArmPhantom

    R, p = phantom_pose(u.model, u.data)
    point = skin_point(ArmPhantom(), R, p, -0.12, 0.0)
    q = probe_down_quat(R)
    a = np.concatenate([point - np.array([0, 0, 0.01]), quat_to_rotvec(q), [2.0]])
    terminated = False
    for _ in range(600):
        obs, _, terminated, truncated, info = env.step(a)
        if terminated:
            break
    assert terminated and info["safety_stop"] and info["protective_stop"] and info["peak_contact_force"] > 2.0
    with pytest.raises(RuntimeError, match="reset"):
        u.step(a)
    env.close()


def test_delta_mode_moves_the_target_by_the_documented_increment():
    env = gym.make("russ_sim/StaticScan-v0", action_mode="delta", observe_rgb=False, observe_depth=False)
    obs, _ = env.reset(seed=0)
    start = obs["probe_pose"][:3].copy()
    for _ in range(50):  # +x at full scale (input clipped to 1) for 0.5 s: 0.1 m of target motion
        obs, *_ = env.step(np.array([2.0, 0, 0, 0, 0, 0, 0]))
    target = env.unwrapped._last_target.position
    assert np.allclose(target - start, [0.1, 0, 0], atol=1e-6)  # start: the pose after the first step
    for _ in range(100):  # zero increments: the target stays, the probe settles on it
        obs, *_ = env.step(np.zeros(7))
    assert np.linalg.norm(obs["probe_pose"][:3] - target) < 0.002
    env.close()


def test_make_vec_async_runs():
    # "spawn": a forked child would inherit this process's GL contexts and threads
    envs = gym.make_vec("russ_sim/StaticScan-v0", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"},
                        observe_rgb=False, observe_depth=False, observe_bmode=False, action_mode="delta",
                        still_every_s=0.0)
    obs, _ = envs.reset(seed=0)
    for _ in range(5):
        obs, rew, term, trunc, info = envs.step(np.zeros((2, 7)))
    assert obs["probe_pose"].shape == (2, 7) and rew.shape == (2,)
    envs.close()


def _delayed_run(steps=14, **kw):
    """Observations and the state after each step of an env that holds its pose."""
    from russ_sim.envs.scan_env import ScanEnv

    from russ_sim.control.scenarios import approach
    from russ_sim.phantom.pose import phantom_pose, skin_point
    from russ_sim.planning.orientation import probe_down_quat
    from russ_sim.phantom import ArmPhantom

    env = ScanEnv(task="static_scan", sensor_latency_frames=1, still_every_s=0.0, **kw)
    env.reset(seed=3)
    R, p = phantom_pose(env.model, env.data)
    on_skin = skin_point(ArmPhantom(), R, p, -0.12, 0.0)
    approach(env.loop, on_skin, probe_down_quat(R), 5.0)  # pressed on the arm (outside the env's steps)
    a = np.concatenate([on_skin, quat_to_rotvec(probe_down_quat(R)), [5.0]])
    out = []
    for k in range(steps):
        a[:3] = on_skin + R[:, 0] * 0.0005 * k  # slide along the arm: every frame images other tissue
        obs, *_ = env.step(a)
        d = env.data
        out.append((obs, (d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(), d.time)))
    env.close()
    return out, env.config


def test_delayed_sensors_show_the_state_one_frame_period_before():
    """With sensor_latency_frames=1 the B-mode observed at an ultrasound tick is the render
    of the state at the tick before (one period, 20 ms), not of the current one."""
    import mujoco

    from russ_sim.scene import build_model
    from russ_sim.sensors import UltrasoundProbe

    run, cfg = _delayed_run()
    m = build_model()
    d = mujoco.MjData(m)
    probe = UltrasoundProbe(m)
    every = cfg.ultrasound_every
    checked = 0
    for k in range(every + 1, len(run)):
        step = k + 2  # reset leaves the env at step 1; run[k] is after step k + 2
        if step % every:
            continue
        qpos, mpos, mquat, t = run[k - every][1]
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:], d.time = qpos, mpos, mquat, t
        mujoco.mj_kinematics(m, d)
        np.testing.assert_array_equal(run[k][0]["bmode"], probe.render(d).image)
        now = run[k][1]
        d.qpos[:], d.time = now[0], now[3]
        mujoco.mj_kinematics(m, d)
        assert not np.array_equal(run[k][0]["bmode"], probe.render(d).image)
        checked += 1
    assert checked >= 4


def test_sensor_process_gives_the_in_process_frames():
    """The sensor process renders the same frames as the env's own delayed sensors (same
    seed, same steps), and a process-only option without the latency is refused."""
    inline, _ = _delayed_run(steps=10)
    remote, _ = _delayed_run(steps=10, sensor_process=True)
    for (a, _), (b, _) in zip(inline, remote):
        for key in ("rgb", "depth", "bmode"):
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="sensor_latency_frames=1"):
        gym.make("russ_sim/StaticScan-v0", sensor_process=True)
