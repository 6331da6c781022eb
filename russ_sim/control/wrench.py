"""External wrench at the probe from joint torques, as the iiwa's joint torque sensors give it.

    τ_ext = M(q) q̈ + b(q, q̇) + D_j q̇ − τ_meas,     F_ext = (Jᵀ)⁺ τ_ext

τ_meas are the joint torque sensors (`torque_joint1…7`), q̈ the finite difference of
measured joint velocities, M and b the robot model (with the tool's load data, as
KUKA's controller is given it), D_j the joint damping. τ_ext is low-pass filtered. The
result is the wrench the environment exerts on the probe, in the probe frame {p}.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np

from russ_sim.control._kernels import wrench_kernel
from russ_sim.control.impedance import Dynamics, RobotIndex

_ZERO7 = np.zeros(7)


class WrenchEstimatorState(NamedTuple):
    qvel_prev: np.ndarray | None = None
    tau_ext: np.ndarray | None = None  # filtered external joint torque (7,)


class WrenchEstimate(NamedTuple):
    wrench_probe: np.ndarray  # (6,) [F; τ] the environment exerts on the probe, probe frame (N, N·m)
    tau_ext: np.ndarray  # (7,) filtered external joint torques (N·m)
    state: WrenchEstimatorState

    @property
    def contact_force(self) -> float:
        """Pressing force along the beam (N): −F_z in {p}, >= 0 when pushing into tissue."""
        return max(0.0, -float(self.wrench_probe[2]))


def sensor_torques(data: mujoco.MjData, index: RobotIndex) -> np.ndarray:
    """Readings of the 7 joint torque sensors (N·m)."""
    return data.sensordata[index.torque_sensor_adr]


def estimate_wrench(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    index: RobotIndex,
    state: WrenchEstimatorState,
    dt: float,
    cutoff_hz: float = 30.0,
    dyn: Dynamics | None = None,
    kinematics=None,
) -> WrenchEstimate:
    """One update of the estimator, `dt` (s) after the previous one.

    q̈ is the mean acceleration over those `dt` seconds, (q̇ − q̇_prev)/dt. Read right
    after `mj_step`, the mass matrix, bias forces, sensors and Jacobian in `data` belong
    to the start of the last physics step and qvel to its end (≤ 1 ms apart).
    dyn: `Dynamics` already updated to this state, when the caller has it.
    kinematics: callable(data) -> ((6, nv) probe Jacobian, (3, 3) probe rotation) of the
    robot's own model (sensors/errors.py RobotKinematics.site_jacobian); None: MuJoCo's true ones.
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt!r}")
    if dyn is None:
        dyn = Dynamics(model).update(model, data, index)
    d0 = int(index.dof[0])
    qd = data.qvel[d0:d0 + 7].copy()
    first = state.qvel_prev is None
    if kinematics is None:
        jac, R = dyn.jac, data.site_xmat[index.site].reshape(3, 3)
    else:
        jac, R = kinematics(data)
    tau_ext = np.empty(7)
    wrench_probe = np.empty(6)
    wrench_kernel(
        dyn.M, d0, qd, qd if first else state.qvel_prev, dt, data.qfrc_bias, model.dof_damping,
        data.sensordata, index.torque_sensor_adr, _ZERO7 if first else state.tau_ext,
        1.0 if first else 1.0 - math.exp(-2 * math.pi * cutoff_hz * dt),
        jac, R, tau_ext, wrench_probe,
    )
    return WrenchEstimate(wrench_probe, tau_ext, WrenchEstimatorState(qd, tau_ext))


def probe_contact_wrench(model: mujoco.MjModel, data: mujoco.MjData, body: str = "us_probe") -> np.ndarray:
    """Ground truth: total contact force (3,) on the probe body from MuJoCo's contacts, base frame."""
    bid = model.body(body).id
    total = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        b1 = model.geom_bodyid[c.geom1]
        b2 = model.geom_bodyid[c.geom2]
        if bid not in (b1, b2):
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        frame = c.frame.reshape(3, 3)  # rows: normal, tangent1, tangent2 (normal from geom1 to geom2)
        f_world = frame.T @ f6[:3]  # force geom1 exerts on geom2
        total += f_world if b2 == bid else -f_world
    return total
