"""Cartesian impedance control of the probe (paper Eq. 3) from MuJoCo dynamics.

    τ = Jᵀ [K (x_d − x) + D (ẋ_d − ẋ) + F_d] + b(q, q̇) + N τ_null

J is the 6×7 Jacobian of the `probe` site, b = `qfrc_bias` (gravity + Coriolis), D is
set from the operational-space inertia Λ = (J M⁻¹ Jᵀ)⁻¹ for a chosen damping ratio, and
N = I − Jᵀ J̄ᵀ (J̄ = M⁻¹ Jᵀ Λ, dynamically consistent) projects a posture term into the
null space of the redundant 7th DoF.

Stiffness is set in the probe frame {p}: the tracked translations x, y and the three
rotations are stiff, the beam axis z is compliant and carries the desired contact force.
An optional integral term on the estimated contact force (from joint torques, see
`wrench.py`) removes the steady force error the axial spring would otherwise leave
(K_z·indentation); `force_ki = 0` gives the plain Eq. 3 law.

`impedance_torques` is a pure function of (model, data, target, gains, state): it reads
the model and data, writes neither, and returns the torques and the next state. Only
the simulation loop writes `data.ctrl`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from russ_sim.control import _kernels as _k
from russ_sim.control._kernels import impedance_kernel, target_check

ROBOT_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
_ZERO6 = np.zeros(6)
HOME_QPOS = np.array([0.0, 0.785398, 0.0, -1.5708, 0.0, 0.0, 0.0])  # iiwa14.xml keyframe `home`


@dataclass(frozen=True)
class ImpedanceGains:
    """Gains of the law. Units: N/m, N·m/rad, N·m/rad for the posture term, 1/s."""

    k_trans: float = 2000.0  # probe x, y (tracked translations; paper: 2000 N/m)
    k_rot: float = 200.0  # all three rotations (paper: 200 N·m/rad)
    k_axial: float = 300.0  # probe z, the compliant DoF (paper: 125–500 N/m)
    damping_ratio: float = 0.8
    # Nominal tissue stiffness used only to damp the axial DoF in contact (N/m).
    k_contact_nominal: float = 1500.0
    k_null: float = 20.0
    d_null: float = 4.0
    force_ki: float = 4.0  # integral gain on the contact-force error (1/s); 0 = plain Eq. 3
    force_integral_max: float = 8.0  # N, anti-windup bound
    contact_threshold: float = 0.3  # N: below this the probe counts as out of contact
    max_position_error: float = 0.05  # m, saturation of x_d − x per control step
    max_rotation_error: float = 0.5  # rad
    reach_min: float = 0.25  # m from the shoulder: closer targets are pushed out
    reach_max: float = 0.9  # m from the shoulder (full stretch 1.09 m): stay clear of the elbow singularity
    joint_limit_margin: float = 0.09  # rad (≈5°): repulsion starts this far from a limit
    joint_limit_stiffness: float = 2000.0  # N·m/rad: outweighs the task torque before the stop
    velocity_limit_fraction: float = 0.9  # brake joints above this fraction of the rated speed
    velocity_brake_time: float = 0.05  # s, time constant of that brake

    @functools.cached_property
    def kernel_params(self) -> np.ndarray:
        """The gains in the layout `_kernels.impedance_kernel` reads."""
        p = np.empty(_k.N_PARAMS)
        p[_k.P_K_TRANS], p[_k.P_K_ROT], p[_k.P_K_AXIAL] = self.k_trans, self.k_rot, self.k_axial
        p[_k.P_ZETA], p[_k.P_K_CONTACT] = self.damping_ratio, self.k_contact_nominal
        p[_k.P_K_NULL], p[_k.P_D_NULL] = self.k_null, self.d_null
        p[_k.P_K_LIM], p[_k.P_LIM_MARGIN] = self.joint_limit_stiffness, self.joint_limit_margin
        p[_k.P_MAX_POS_ERR], p[_k.P_MAX_ROT_ERR] = self.max_position_error, self.max_rotation_error
        p[_k.P_REACH_MIN], p[_k.P_REACH_MAX] = self.reach_min, self.reach_max
        p[_k.P_VEL_FRACTION], p[_k.P_BRAKE_TIME] = self.velocity_limit_fraction, self.velocity_brake_time
        return p

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"ImpedanceGains.{name} must be finite and >= 0, got {value!r}")
        if not 125.0 <= self.k_axial <= 5000.0:
            raise ValueError(f"k_axial must be in [125, 5000] N/m (paper: 125–500), got {self.k_axial}")


class Target(NamedTuple):
    """Desired probe pose in the base frame and contact force along probe z."""

    position: np.ndarray  # (3,) m
    quat: np.ndarray  # (4,) wxyz
    force: float = 0.0  # N, >= 0, pushing along +z of the probe (into tissue)
    velocity: np.ndarray | None = None  # (6,) optional feed-forward twist [v; ω], base frame


class ControllerState(NamedTuple):
    force_integral: float = 0.0  # N


class ControlOutput(NamedTuple):
    torque: np.ndarray  # (7,) N·m, clipped to the actuator limits
    state: ControllerState
    clipped_torque: bool  # some joint torque hit its limit
    clipped_target: bool  # target pulled into the reachable shell / error saturated
    joint_limit_active: bool  # a joint is within the limit margin
    velocity_limit_active: bool  # a joint is braked for exceeding its rated speed fraction
    position_error: np.ndarray  # (3,) m, x_d − x (after clipping), base frame
    rotation_error: np.ndarray  # (3,) rad, rotation vector of R_d Rᵀ, base frame
    q: np.ndarray  # (7,) joint positions the law was evaluated at
    qvel: np.ndarray  # (7,) joint velocities the law was evaluated at
    tau_unclipped: np.ndarray  # (7,) N·m before the torque limits
    stiffness_joint: np.ndarray  # (7, 7) K_q = −∂τ/∂q
    damping_joint: np.ndarray  # (7, 7) D_q = −∂τ/∂q̇
    hold_constant: np.ndarray  # (7,) c = τ + K_q q + D_q q̇: the hold is τ(q, q̇) = c − K_q q − D_q q̇


class RobotIndex(NamedTuple):
    """Addresses of the robot in a compiled model (look up once, reuse every step)."""

    site: int
    qpos: np.ndarray
    dof: np.ndarray
    actuators: np.ndarray
    torque_low: np.ndarray
    torque_high: np.ndarray
    q_low: np.ndarray
    q_high: np.ndarray
    torque_sensor_adr: np.ndarray  # sensordata addresses of torque_joint1…7
    velocity_limit: np.ndarray  # rad/s, rated joint speeds (custom numeric iiwa14_velocity_limit)


def robot_index(model: mujoco.MjModel, site: str = "probe") -> RobotIndex:
    """Find the robot's joints, actuators and the control site by name."""
    try:
        site_id = model.site(site).id
    except KeyError:
        names = [model.site(i).name for i in range(model.nsite)]
        raise ValueError(f"site {site!r} not in the model; available sites: {names}") from None
    jids = [model.joint(n).id for n in ROBOT_JOINTS]
    dofs = np.array([model.jnt_dofadr[j] for j in jids])
    if not np.all(np.diff(dofs) == 1):
        raise ValueError("joint1…joint7 must be consecutive DoFs (attach the robot before other jointed bodies)")
    acts = np.array([model.actuator(n).id for n in ROBOT_JOINTS])
    return RobotIndex(
        site=site_id,
        qpos=np.array([model.jnt_qposadr[j] for j in jids]),
        dof=np.array([model.jnt_dofadr[j] for j in jids]),
        actuators=acts,
        torque_low=model.actuator_ctrlrange[acts, 0].copy(),
        torque_high=model.actuator_ctrlrange[acts, 1].copy(),
        q_low=model.jnt_range[jids, 0].copy(),
        q_high=model.jnt_range[jids, 1].copy(),
        torque_sensor_adr=np.array([model.sensor_adr[model.sensor(f"torque_{n}").id] for n in ROBOT_JOINTS]),
        velocity_limit=np.array(model.numeric("iiwa14_velocity_limit").data, dtype=float),
    )


def validate_target(target: Target) -> Target:
    """Finite values, unit quaternion, non-negative force; raise ValueError otherwise."""
    pos = np.asarray(target.position, dtype=float).reshape(-1)
    quat = np.asarray(target.quat, dtype=float).reshape(-1)
    vel = None if target.velocity is None else np.asarray(target.velocity, dtype=float).reshape(-1)
    try:
        force = float(target.force)
    except (TypeError, ValueError):
        raise ValueError(f"target.force must be a number (N), got {target.force!r}") from None
    if pos.shape != (3,):
        raise ValueError(f"target.position must be 3 finite numbers (m), got {target.position!r}")
    if quat.shape != (4,):
        raise ValueError(f"target.quat must be 4 finite numbers (wxyz), got {target.quat!r}")
    if vel is not None and vel.shape != (6,):
        raise ValueError(f"target.velocity must be 6 finite numbers [v; ω] or None, got {target.velocity!r}")
    code, norm = target_check(pos, quat, _ZERO6 if vel is None else vel, force)
    if code:
        raise ValueError(_TARGET_ERRORS[code].format(t=target))
    return Target(pos, quat if abs(norm - 1.0) < 1e-12 else quat / norm, force, vel)


_TARGET_ERRORS = {
    1: "target.position must be 3 finite numbers (m), got {t.position!r}",
    2: "target.quat must be 4 finite numbers (wxyz), got {t.quat!r}",
    3: "target.quat has zero norm; give a unit quaternion (wxyz)",
    4: "target.force must be a finite force >= 0 N, got {t.force!r}",
    5: "target.velocity must be 6 finite numbers [v; ω] or None, got {t.velocity!r}",
}


class Dynamics:
    """The MuJoCo terms the law and the wrench estimate read, in reusable buffers.

    `update` fills them from the current `data` (after `mj_forward` or a step): the probe
    Jacobian over all DoFs, M⁻¹Jᵀ from MuJoCo's own factorisation of M (mj_solveM), and the
    dense M. The robot's block is uncoupled from the phantom's DoF, so the robot columns
    are exact.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.jac = np.zeros((6, model.nv))
        self.minv_jac = np.zeros((6, model.nv))
        self.M = np.zeros((model.nv, model.nv))

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, index: RobotIndex) -> "Dynamics":
        mujoco.mj_jacSite(model, data, self.jac[:3], self.jac[3:], index.site)
        mujoco.mj_solveM(model, data, self.minv_jac, self.jac)
        mujoco.mj_fullM(model, data, self.M)
        return self


def impedance_torques(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    target: Target,
    gains: ImpedanceGains,
    index: RobotIndex,
    state: ControllerState = ControllerState(),
    contact_force: float | None = None,
    dt: float | None = None,
    q_posture: np.ndarray | None = None,
) -> ControlOutput:
    """Joint torques of the Cartesian impedance law (Eq. 3) for the current state.

    contact_force: the estimated contact force along probe z (N, >= 0, from the wrench
        estimate); drives the force integral. None leaves the integral unchanged.
    dt: time until the next call (s), for the integral; default the model timestep.
    q_posture: null-space posture (7,), default the `home` keyframe.
    Requires `mj_forward` (or a step) to have run on `data` for the current state.

    Besides τ, the output carries the law's joint-space stiffness K_q = −∂τ/∂q and damping
    D_q = −∂τ/∂q̇ at this state, so a loop running faster than the law can apply the
    first-order hold τ(q, q̇) ≈ τ − K_q (q − q₀) − D_q (q̇ − q̇₀) between updates.
    """
    return _impedance_torques(model, data, validate_target(target), gains, index, state,
                              contact_force, dt, q_posture, Dynamics(model).update(model, data, index))


def _impedance_torques(
    model: mujoco.MjModel, data: mujoco.MjData, target: Target, gains: ImpedanceGains, index: RobotIndex,
    state: ControllerState, contact_force: float | None, dt: float | None, q_posture: np.ndarray | None,
    dyn: Dynamics,
) -> ControlOutput:
    """`impedance_torques` for a validated target and `dyn` already updated to this state."""
    dt = model.opt.timestep if dt is None else dt
    # Desired force along +z_p plus the integral correction (only while in contact).
    in_contact = contact_force is not None and contact_force > gains.contact_threshold
    integral = state.force_integral
    if gains.force_ki > 0 and contact_force is not None:
        if target.force > 0 and in_contact:
            integral += gains.force_ki * (target.force - contact_force) * dt
        else:
            integral *= max(0.0, 1.0 - 5.0 * dt)  # bleed off out of contact
        integral = min(max(integral, -gains.force_integral_max), gains.force_integral_max)
    f_axial = target.force + (integral if target.force > 0 else 0.0)

    tau = np.empty(7)
    tau_c = np.empty(7)
    K_q = np.empty((7, 7))
    D_q = np.empty((7, 7))
    err = np.empty(6)
    flags = np.zeros(4, dtype=np.bool_)
    q = np.empty(7)
    qd = np.empty(7)
    hold_c = np.empty(7)
    impedance_kernel(
        target.position, target.quat, data.site_xpos[index.site], data.site_xmat[index.site].reshape(3, 3),
        dyn.jac, dyn.minv_jac, dyn.M, data.qfrc_bias, data.qpos, data.qvel, int(index.dof[0]), int(index.qpos[0]),
        _ZERO6 if target.velocity is None else target.velocity, f_axial, in_contact,
        HOME_QPOS if q_posture is None else q_posture, index.q_low, index.q_high, index.velocity_limit,
        index.torque_low, index.torque_high, gains.kernel_params, tau, tau_c, K_q, D_q, err, flags, q, qd, hold_c,
    )
    return ControlOutput(
        torque=tau_c,
        state=ControllerState(integral),
        clipped_torque=bool(flags[_k.F_CLIPPED_TORQUE]),
        clipped_target=bool(flags[_k.F_CLIPPED_TARGET]),
        joint_limit_active=bool(flags[_k.F_NEAR_LIMIT]),
        velocity_limit_active=bool(flags[_k.F_TOO_FAST]),
        position_error=err[:3],
        rotation_error=err[3:],
        q=q,
        qvel=qd,
        tau_unclipped=tau,
        stiffness_joint=K_q,
        damping_joint=D_q,
        hold_constant=hold_c,
    )
