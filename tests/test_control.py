"""Cartesian impedance control (Eq. 3) against physics: holding, stepping, pressing,
sliding on the bumpy skin, and bad targets."""

import mujoco
import numpy as np
import pytest

from russ_sim.control.scenarios import press, slide
from russ_sim.control import ControlLoop, ImpedanceGains, Target, impedance_torques, robot_index
from russ_sim.scene import SceneConfig, build_model, reset_to_home


def _pose(m, d):
    sid = m.site("probe").id
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, d.site_xmat[sid])
    return d.site_xpos[sid].copy(), q


def _angle_deg(q1, q2):
    return np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q1, q2))))))


def test_gravity_compensation_alone_holds_pose(rng):
    m = build_model(SceneConfig(with_phantom=False))
    d = mujoco.MjData(m)
    sid = m.site("flange").id
    poses = 0
    while poses < 3:
        reset_to_home(m, d)
        d.qpos[:7] += rng.uniform(-0.5, 0.5, 7)
        mujoco.mj_forward(m, d)
        if d.ncon:  # starts touching the table: not a free-space pose
            continue
        poses += 1
        start = d.site_xpos[sid].copy()
        for _ in range(2000):  # 2 s: τ = b(q, q̇) from MuJoCo, nothing else
            d.ctrl[:7] = d.qfrc_bias[:7]
            mujoco.mj_step(m, d)
        assert np.linalg.norm(d.site_xpos[sid] - start) < 1e-3


@pytest.mark.parametrize("control_hz", [100.0, 1000.0])
@pytest.mark.parametrize("direction", [(0, 1, 0), (1, 0, 0), (0, 0, 1), (0.6, -0.6, -0.5)])
def test_free_space_50mm_step_settles(scene, control_hz, direction):
    m, d = scene
    loop = ControlLoop(m, d, control_hz=control_hz)
    p0, q0 = _pose(m, d)
    u = np.asarray(direction, float)
    target = Target(p0 + 0.05 * u / np.linalg.norm(u), q0, 0.0)
    n_1s = int(1.0 / loop.control_dt)
    loop.step(target, n_control=n_1s)
    worst_p, worst_r = 0.0, 0.0
    for _ in range(n_1s // 2):  # from 1.0 s to 1.5 s: stays settled
        loop.step(target)
        p, q = _pose(m, d)
        worst_p = max(worst_p, np.linalg.norm(p - target.position))
        worst_r = max(worst_r, _angle_deg(q, q0))
    assert worst_p < 1e-3, worst_p
    assert worst_r < 0.5, worst_r


def test_hold_at_100hz_matches_law_every_step(scene_model):
    traj = {}
    for hz in (100.0, 1000.0):
        d = mujoco.MjData(scene_model)
        reset_to_home(scene_model, d)
        loop = ControlLoop(scene_model, d, control_hz=hz)
        p0, q0 = _pose(scene_model, d)
        pts = []
        for _ in range(30):
            loop.step(Target(p0 + [0.0, 0.05, -0.03], q0, 0.0), n_control=int(0.02 / loop.control_dt))
            pts.append(_pose(scene_model, d)[0])
        traj[hz] = np.array(pts)
    assert np.max(np.linalg.norm(traj[100.0] - traj[1000.0], axis=1)) < 5e-4


def test_press_5N_force_error_and_wrench_estimate():
    r = press(force=5.0)
    assert abs(r.force_true - 5.0) < 0.5, r
    assert r.wrench_error_rel < 0.10, r
    # ~5 N sinks the probe a few mm into the documented 1.5 N/mm tissue.
    assert 2e-3 < r.probe_depth < 6e-3, r
    assert r.tissue_stiffness == pytest.approx(1500.0, rel=0.05)


def test_press_without_force_loop_leaves_the_axial_spring_error():
    """With force_ki = 0 (plain Eq. 3) the axial spring K_z·δ takes its share: the force
    falls short by K_z δ, as physics says: F = F_d − K_z δ with δ = F / k_tissue."""
    gains = ImpedanceGains(force_ki=0.0)
    r = press(force=5.0, gains=gains)
    expected = 5.0 / (1.0 + gains.k_axial / 1500.0)
    assert r.force_true == pytest.approx(expected, abs=0.1), r


@pytest.mark.slow
def test_slide_100mm_follows_bumpy_skin():
    r = slide(distance=0.10, speed=0.01, force=5.0, start=(-0.05, 0.0))
    assert r.contact_fraction > 0.99
    assert r.lateral_error_max < 2e-3
    assert 4.0 <= r.force_min and r.force_max <= 6.0, (r.force_min, r.force_max)
    assert -1e-3 < r.gap_min and r.gap_max < 1e-3, (r.gap_min, r.gap_max)


@pytest.mark.parametrize(
    "target, field",
    [
        (Target(np.array([np.nan, 0, 0.3]), np.array([1.0, 0, 0, 0])), "position"),
        (Target(np.array([0.5, 0, 0.3]), np.array([np.inf, 0, 0, 0])), "quat"),
        (Target(np.array([0.5, 0, 0.3]), np.zeros(4)), "quat"),
        (Target(np.array([0.5, 0, 0.3]), np.array([1.0, 0, 0, 0]), force=-1.0), "force"),
        (Target(np.array([0.5, 0, 0.3]), np.array([1.0, 0, 0, 0]), force=float("nan")), "force"),
        (Target(np.array([0.5, 0, 0.3]), np.array([1.0, 0, 0, 0]), velocity=np.full(6, np.nan)), "velocity"),
    ],
)
def test_bad_target_raises_value_error(scene, target, field):
    m, d = scene
    loop = ControlLoop(m, d)
    qpos = d.qpos.copy()
    with pytest.raises(ValueError, match=field):
        loop.step(target)
    np.testing.assert_array_equal(d.qpos, qpos)  # nothing stepped


def test_far_target_is_clipped_and_reported(scene):
    m, d = scene
    loop = ControlLoop(m, d)
    _, q0 = _pose(m, d)
    flags = []
    for _ in range(300):  # 3 s towards a point 3 m away
        s = loop.step(Target(np.array([3.0, 0.5, 0.4]), q0, 0.0))
        flags.append(s.control.clipped_target)
        assert np.all(np.isfinite(d.qpos)) and np.all(np.abs(d.qvel[:7]) < 3.0)
    assert all(flags)
    idx = loop.index
    q = d.qpos[idx.qpos]
    assert np.all(q >= idx.q_low - 1e-3) and np.all(q <= idx.q_high + 1e-3)
    reach = np.linalg.norm(d.site_xpos[idx.site] - np.array([0.0, 0.0, 0.36]))
    assert reach < ImpedanceGains().reach_max + 0.05


def test_target_past_joint_limit_is_stopped_and_reported(scene):
    """A target that keeps turning the probe about its own axis (always 10° ahead of the
    current orientation, as a held 'rotate' command) winds the arm up until a joint reaches
    its limit: the limit spring holds every joint inside its range, and the output says so."""
    m, d = scene
    loop = ControlLoop(m, d)
    p0, _ = _pose(m, d)
    c, s_ = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    seen_limit = False
    for _ in range(600):
        R = d.site_xmat[m.site("probe").id].reshape(3, 3)
        qt = np.empty(4)
        mujoco.mju_mat2Quat(qt, (R @ Rz).ravel())
        out = loop.step(Target(p0, qt, 0.0))
        seen_limit |= out.control.joint_limit_active
        assert np.all(np.isfinite(d.qpos))
    assert seen_limit
    q = d.qpos[loop.index.qpos]
    assert np.all(q >= loop.index.q_low - 0.01) and np.all(q <= loop.index.q_high + 0.01)
    # The winding went as far as a range allows: some joint sits in its limit margin.
    margin = ImpedanceGains().joint_limit_margin
    assert np.any((q < loop.index.q_low + margin) | (q > loop.index.q_high - margin))


def test_law_is_a_pure_function(scene):
    m, d = scene
    mujoco.mj_forward(m, d)
    before = (d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.qacc.copy())
    p0, q0 = _pose(m, d)
    out = impedance_torques(m, d, Target(p0 + 0.01, q0, 2.0), ImpedanceGains(), robot_index(m))
    for a, b in zip(before, (d.qpos, d.qvel, d.ctrl, d.qacc)):
        np.testing.assert_array_equal(a, b)
    assert out.torque.shape == (7,) and np.all(np.isfinite(out.torque))
    # The reported joint stiffness is the derivative of the law: check every column by
    # finite differences. They agree to ~2 %: the hold leaves out ∂b/∂q and ∂J/∂q terms.
    idx = robot_index(m)
    for j in range(7):
        d2 = mujoco.MjData(m)
        d2.qpos[:] = d.qpos
        d2.qpos[idx.qpos[j]] += 1e-6
        mujoco.mj_forward(m, d2)
        out2 = impedance_torques(m, d2, Target(p0 + 0.01, q0, 2.0), ImpedanceGains(), idx)
        fd = -(out2.tau_unclipped - out.tau_unclipped) / 1e-6
        col = out.stiffness_joint[:, j]
        assert np.linalg.norm(fd - col) < 0.025 * np.linalg.norm(col) + 2.0, j


def test_control_rate_must_divide_physics_rate(scene):
    m, d = scene
    with pytest.raises(ValueError, match="divide the physics rate"):
        ControlLoop(m, d, control_hz=333.0)
    with pytest.raises(ValueError, match=">= 100 Hz"):
        ControlLoop(m, d, control_hz=50.0)
