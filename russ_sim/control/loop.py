"""The simulation loop: the one place that writes `data.ctrl` and calls `mj_step`.

The impedance law (Eq. 3) and the wrench estimate run at `control_hz` (≥ 100 Hz, a
divisor of the physics rate). Between two law updates every physics step (1 kHz)
applies the law's first-order hold τ = τ₀ − K_q (q − q₀) − D_q (q̇ − q̇₀), with the
joint-space stiffness and damping the law returned: the Cartesian spring and damper
stay live at 1 kHz (the fast wrist modes need it) while the model terms (J, M, Λ, b,
null-space projector) are refreshed at the control rate. With control_hz equal to the
physics rate the law itself runs every step.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from russ_sim.control._kernels import hold_torque
from russ_sim.control.impedance import (
    ControlOutput,
    ControllerState,
    ImpedanceGains,
    Target,
    Dynamics,
    _impedance_torques,
    robot_index,
    validate_target,
)
from russ_sim.control.safety import ProtectiveStop
from russ_sim.control.wrench import WrenchEstimate, WrenchEstimatorState, estimate_wrench


class LoopStep(NamedTuple):
    control: ControlOutput
    wrench: WrenchEstimate


class ControlLoop:
    """Physics + Cartesian impedance control of the probe.

    model/data: the compiled scene. control_hz: law rate (Hz), must divide the physics
    rate (1/timestep). q_posture: null-space posture (default: `home`).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        gains: ImpedanceGains = ImpedanceGains(),
        control_hz: float = 100.0,
        q_posture: np.ndarray | None = None,
    ) -> None:
        physics_hz = 1.0 / model.opt.timestep
        decimation = physics_hz / control_hz
        if control_hz < 100 or decimation < 1 or abs(decimation - round(decimation)) > 1e-6:
            raise ValueError(
                f"control_hz must be >= 100 Hz and divide the physics rate {physics_hz:g} Hz "
                f"(e.g. {physics_hz:g}, {physics_hz / 2:g}, {physics_hz / 5:g}, {physics_hz / 10:g}); got {control_hz!r}"
            )
        self.model = model
        self.data = data
        self.gains = gains
        self.decimation = int(round(decimation))
        self.control_dt = self.decimation * model.opt.timestep
        self.index = robot_index(model)
        if not (np.all(np.diff(self.index.dof) == 1) and np.all(np.diff(self.index.qpos) == 1)):
            raise ValueError("the robot's joints must be contiguous in qpos/qvel (attach the robot first)")
        self._q = slice(int(self.index.qpos[0]), int(self.index.qpos[0]) + 7)
        self._v = slice(int(self.index.dof[0]), int(self.index.dof[0]) + 7)
        self._a = self.index.actuators
        if not np.all(np.diff(self._a) == 1):
            raise ValueError("the robot's actuators must be contiguous (joint1…joint7 in order)")
        self._dyn = Dynamics(model)
        self.q_posture = q_posture
        # Optional (n, 7) array: when set, every physics step's torques are written to it
        # row by row (benchmarks replay them open loop to time raw mj_step on the same path).
        self.ctrl_log: np.ndarray | None = None
        self._log_row = 0
        # Optional callable(data) run before every physics step: the env moves the
        # phantom's mocap body there, so a move is smooth at 1 kHz, not in 10 ms jumps.
        self.before_physics_step = None
        # Optional ProtectiveStop (control/safety.py): force checked after every physics step.
        self.protective_stop: ProtectiveStop | None = None
        # Optional callable(tau) adding the joint torque sensors' error to their (7,) readings
        # in place (sensors/errors.py TorqueSensorError), before each wrench estimate reads them.
        self.torque_sensor_error = None
        # Optional callable(data) -> (probe Jacobian, probe rotation) of the robot's own
        # kinematics model, which its wrench estimate maps the joint torques with (None: the true ones).
        self.wrench_kinematics = None
        ts = self.index.torque_sensor_adr
        self._tau = slice(int(ts[0]), int(ts[0]) + 7) if np.all(np.diff(ts) == 1) else None
        self.reset()

    def reset(self) -> None:
        """Forget controller and estimator state (call after changing qpos by hand)."""
        self.ctrl_state = ControllerState()
        self.est_state = WrenchEstimatorState()
        self.last: LoopStep | None = None
        if self.protective_stop is not None:
            self.protective_stop.reset()

    def _log(self, d: mujoco.MjData) -> None:
        if self.ctrl_log is not None and self._log_row < len(self.ctrl_log):
            self.ctrl_log[self._log_row] = d.ctrl[self._a]
            self._log_row += 1

    def _read_torque_sensors(self, d: mujoco.MjData) -> None:
        """The sensors' readings of this state: MuJoCo's exact joint torques plus the sensors'
        error (mj_step recomputes sensordata, so the error never accumulates)."""
        if self.torque_sensor_error is not None:
            if self._tau is None:
                raise RuntimeError("torque sensor errors need the torque sensors contiguous in sensordata")
            self.torque_sensor_error(d.sensordata[self._tau])

    def step(self, target: Target, n_control: int = 1) -> LoopStep:
        """Advance `n_control` control periods towards `target`; return the last update."""
        target = validate_target(target)
        m, d, idx, dyn = self.model, self.data, self.index, self._dyn
        qpos, qvel, ctrl = d.qpos, d.qvel, d.ctrl
        q_adr, v_adr, a_adr = self._q.start, self._v.start, int(self._a[0])
        logging = self.ctrl_log is not None
        hook = self.before_physics_step
        stop = self.protective_stop
        if stop is not None:
            stop.start_period()
        for _ in range(n_control):
            braking = stop is not None and stop.tripped
            if self.last is None:
                mujoco.mj_forward(m, d)
                dyn.update(m, d, idx)
                self._read_torque_sensors(d)
                est = estimate_wrench(m, d, idx, self.est_state, self.control_dt, dyn=dyn, kinematics=self.wrench_kinematics)
            else:
                est = self.last.wrench  # dyn already holds this state (updated after the last step)
            if not braking:
                out = _impedance_torques(
                    m, d, target, self.gains, idx, self.ctrl_state,
                    est.contact_force, self.control_dt, self.q_posture, dyn,
                )
                self.ctrl_state = out.state
                ctrl[a_adr:a_adr + 7] = out.torque
                c, Kq, Dq = out.hold_constant, out.stiffness_joint, out.damping_joint
            else:
                out = self.last.control
            m_diag = np.diag(dyn.M)[v_adr:v_adr + 7] if stop is not None else None
            for k in range(self.decimation):
                if braking:
                    ctrl[a_adr:a_adr + 7] = stop.brake(d, m_diag)
                elif k:
                    # Between law updates: τ = c − K_q q − D_q q̇ (MuJoCo clamps ctrl to the torque limits).
                    hold_torque(c, Kq, Dq, qpos, qvel, ctrl, q_adr, v_adr, a_adr)
                if logging:
                    self._log(d)
                if hook is not None:
                    hook(d)
                mujoco.mj_step(m, d)
                if stop is not None:
                    braking = stop.check(d)  # the braking law acts from the next physics step
            # After mj_step, data's kinematics are those the next law update reads: share them.
            dyn.update(m, d, idx)
            self._read_torque_sensors(d)
            est = estimate_wrench(m, d, idx, est.state, self.control_dt, dyn=dyn, kinematics=self.wrench_kinematics)
            self.est_state = est.state
            self.last = LoopStep(out, est)
        return self.last
