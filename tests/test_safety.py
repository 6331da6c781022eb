"""The probe's safety: the floor zone keeps targets off the table, the protective stop acts
within a physics step, and no joint leaves its range — checked against MuJoCo's contact
forces at every 1 ms physics step."""

import numpy as np
import pytest

from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.control import ImpedanceGains, Target, probe_contact_wrench
from russ_sim.control.safety import FLOOR_MARGIN_M, safe_target
from russ_sim.envs.scan_env import ScanEnv
from russ_sim.phantom import ArmPhantom
from russ_sim.transforms import quat_to_rotvec

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # wxyz: 180° about x, beam axis pointing down


class PhysicsWatch:
    """Before every physics step: the largest true contact force on the probe (N) and the
    largest excursion of any limited joint past its range (m or rad)."""

    def __init__(self, env: ScanEnv) -> None:
        self.m = env.model
        self.limited = self.m.jnt_limited.astype(bool)
        self.force = 0.0
        self.excess = 0.0
        self.steps = 0

    def __call__(self, d) -> None:
        m = self.m
        self.force = max(self.force, float(np.linalg.norm(probe_contact_wrench(m, d))))
        q = d.qpos[m.jnt_qposadr[self.limited]]
        lo, hi = m.jnt_range[self.limited].T
        self.excess = max(self.excess, float(np.max(np.maximum(lo - q, q - hi))))
        self.steps += 1


def _env(**kw) -> ScanEnv:
    env = ScanEnv(task="static_scan", observe_rgb=False, observe_depth=False, observe_bmode=False,
                  still_every_s=0.0, start_parked=False, **kw)
    env.reset(seed=0)
    return env


def _drive(env: ScanEnv, hover, target, force: float, steps: int):
    """Hover at `hover` (probe down, across the arm), then command `target` with `force`,
    watching every physics step."""
    R, _ = phantom_pose(env.model, env.data)
    a = np.concatenate([hover, quat_to_rotvec(probe_down_quat(R)), [0.0]])
    for _ in range(200):
        env.step(a)
    assert np.linalg.norm(env.probe_pose()[:3] - hover) < 0.01
    watch = PhysicsWatch(env)
    env.loop.before_physics_step = watch
    a[:3], a[6] = target, force
    infos = []
    for _ in range(steps):
        *_, terminated, _, info = env.step(a)
        infos.append(info)
        if terminated:
            break
    return watch, infos


@pytest.mark.parametrize("hover, force", [((0.35, 0.25, 0.10), 20.0), ((0.35, 0.25, 0.10), 0.0),
                                          ((0.35, 0.35, 0.40), 20.0)],
                         ids=["10cm-above-20N", "10cm-above-0N", "40cm-above-20N"])
def test_target_inside_the_table_at_full_speed_stays_within_the_limit(hover, force):
    # Beside the board, the target 10-20 cm inside the table and the largest allowed force:
    # the position error saturates, so the probe comes down as fast as the law drives it.
    env = _env()
    watch, infos = _drive(env, np.array(hover), np.array([0.35, 0.25, -0.20]), force, 300)
    limit = env.config.safety_force_n
    assert watch.steps == 10 * len(infos)
    assert watch.force <= 1.2 * limit, f"true contact force {watch.force:.1f} N in a physics step, limit {limit} N"
    assert watch.excess <= 1e-3, f"a joint went {watch.excess:.4f} past its range"
    assert all(i["target_clipped"] for i in infos)
    assert env.probe_pose()[2] > 0.0  # never on the table (z = 0)
    env.close()


def test_protective_stop_acts_within_a_physics_step_and_brakes():
    # Pressed into the arm with a target 4 cm under the skin at the highest force allowed for
    # this limit: the impact overshoots the desired force, and the stop has to catch it.
    env = _env(safety_force_n=8.0, max_force_n=8.0)
    R, p = phantom_pose(env.model, env.data)
    on_skin = skin_point(ArmPhantom(), R, p, -0.12, 0.0)
    watch, infos = _drive(env, on_skin + [0, 0, 0.03], on_skin - [0, 0, 0.04], 8.0, 300)
    last = infos[-1]
    assert last["protective_stop"] and last["safety_stop"]
    assert watch.force <= 1.2 * 8.0, f"true contact force {watch.force:.2f} N, limit 8 N"
    assert watch.excess <= 1e-3
    # the stop's own reading (touch sensors) is the contact's normal force: it saw the peak
    assert last["peak_contact_force"] > 8.0
    assert last["peak_contact_force"] == pytest.approx(watch.force, rel=0.05)
    # after the stop the braking law holds no spring: the contact pushes the probe out and
    # the joints come to rest (stepped through the loop: the env ended the episode)
    stop = env.loop.protective_stop
    for _ in range(50):
        env.loop.step(env._last_target, 1)
    assert stop.tripped and watch.force <= 1.2 * 8.0
    assert np.linalg.norm(probe_contact_wrench(env.model, env.data)) < 8.0
    assert np.abs(env.data.qvel[:7]).max() < 0.05
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.concatenate([on_skin, quat_to_rotvec(probe_down_quat(R)), [1.0]]))
    env.reset(seed=0)  # reset releases the stop
    assert not stop.tripped
    env.close()


def test_safe_target_lifts_the_free_space_equilibrium_above_the_floor():
    g = ImpedanceGains()
    floor = 0.022
    spring_max = g.k_axial * g.max_position_error
    # below the floor with no force: lifted to the floor
    r = safe_target(Target(np.array([0.4, 0.0, -0.1]), DOWN, 0.0), floor, g, in_contact=False)
    assert r.clipped and r.target.position[2] == pytest.approx(floor) and r.target.force == 0.0
    # out of contact, a force the saturated spring cannot balance is capped, and the rest pose
    # x_d − F_total / k_axial (beam down) sits on the floor
    r = safe_target(Target(np.array([0.4, 0.0, 0.0]), DOWN, 20.0), floor, g, in_contact=False)
    assert r.target.force == pytest.approx(spring_max - g.force_integral_max)
    assert r.target.position[2] - (r.target.force + g.force_integral_max) / g.k_axial == pytest.approx(floor)
    # in contact the force is the caller's; the lift uses the most the spring can push back
    r = safe_target(Target(np.array([0.4, 0.0, 0.0]), DOWN, 20.0), floor, g, in_contact=True)
    assert r.target.force == 20.0 and r.target.position[2] == pytest.approx(floor + spring_max / g.k_axial)
    # high enough: untouched (same object)
    t = Target(np.array([0.4, 0.0, 0.2]), DOWN, 5.0)
    r = safe_target(t, floor, g, in_contact=False)
    assert r.target is t and not r.clipped
    # beam pointing up: the force lifts the rest pose, only the position bound applies
    up = np.array([1.0, 0.0, 0.0, 0.0])
    assert not safe_target(Target(np.array([0.4, 0.0, 0.03]), up, 20.0), floor, g, in_contact=True).clipped


def test_env_floor_is_the_board_top_plus_the_margin():
    env = _env()
    board_top = env.model.geom("board").size[2] * 2  # the board lies on the table (z = 0)
    assert env.floor_z == pytest.approx(board_top + FLOOR_MARGIN_M)
    env.close()


def test_delta_actions_add_to_the_command_not_to_the_made_safe_target():
    # Out of contact the force the controller gets is capped, but the command keeps what the
    # increments add up to: once the probe touches, the full commanded force applies.
    env = _env(action_mode="delta")
    a = np.zeros(7)
    a[6] = 1.0  # +delta_force_n per step
    for _ in range(30):
        *_, info = env.step(a)
    g = env.loop.gains
    assert env._last_target.force == pytest.approx(min(30 * env.config.delta_force_n, env.config.max_force_n))
    assert info["target_clipped"]
    capped = safe_target(env._last_target, env.floor_z, g, in_contact=False).target.force
    assert capped == pytest.approx(g.k_axial * g.max_position_error - g.force_integral_max)
    env.close()
