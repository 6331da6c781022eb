"""ScanEnv: the twin as a Gymnasium environment.

One step is one control period (default 10 ms at 100 Hz): the action is the impedance
controller's target (probe pose + contact force); the loop runs the law and 10 physics
steps; the phantom follows its move schedule at every physics step. Sensors render at
their own rates, as integer divisors of the control rate (US 50 fps → every 2 steps;
Kinect 30 fps → every 3 steps = 33.3 fps); between renders the last frame is observed.
With `sensor_latency_frames=1` a sensor's frame is observed one of its periods after its
exposure, rendered meanwhile in a second process with `sensor_process=True`.

Observations are what the real system measures (images, probe pose from forward
kinematics, wrench from joint torques, joint states). Ground truth goes to `info` only.

Safety (russ_sim/control/safety.py): every target is lifted out of the floor zone (the
board's top + 10 mm) before the controller sees it, and a protective stop checks the probe's
contact force after every 1 ms physics step against `safety_force_n`; once it trips, a
braking law drives the robot and the step ends the episode (terminated). `info` reports
`safety_stop`, `protective_stop`, `peak_contact_force` (N, the step's largest normal force)
and `target_clipped`.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from russ_sim.config import TaskConfig, load_task, replace
from russ_sim.control import ControlLoop, Target
from russ_sim.control.safety import FLOOR_MARGIN_M, ProtectiveStop, safe_target
from russ_sim.control.wrench import probe_contact_wrench
from russ_sim.jit import announce_first_compile
from russ_sim.envs.moves import PlanarPose, PhantomMove, bend_at, pose_at, sample_moves
from russ_sim.phantom.articulation import Articulation
from russ_sim.scene import build_model, park_robot, reset_to_home
from russ_sim.scene.compose import SceneConfig
from russ_sim.sensors import CameraConfig, RGBDCamera, UltrasoundProbe
from russ_sim.sensors.errors import (RobotKinematics, camera_errors, joint_offsets, link_errors,
                                     probe_calibration_offset, resolved, torque_sensor_error)
from russ_sim.sensors.ultrasound import UltrasoundConfig
from russ_sim.transforms import mat_to_quat, quat_to_mat, rotvec_to_quat, yaw_quat

WORKSPACE_LOW = np.array([-1.2, -1.2, -0.2])  # m, {b}: the reach of the arm (0.82 m + tool) and a margin
WORKSPACE_HIGH = np.array([1.2, 1.2, 1.5])
IN_CONTACT_N = 0.5  # contact force above which the probe counts as touching


class ScanEnv(gym.Env):
    """The robotic ultrasound scan of the arm phantom (see the module docstring).

    task: a file name in envs/ (without .yaml); config: a TaskConfig to use instead;
    overrides: TaskConfig fields (unknown keys are refused with the valid list).
    """

    metadata = {"render_modes": ["rgb_array", "depth_array"], "render_fps": 25}

    def __init__(self, task: str = "motion_aware_scan", render_mode: str | None = None,
                 config: TaskConfig | None = None, **overrides: Any) -> None:
        self.config = replace(config, **overrides) if config is not None else load_task(task, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        c = self.config
        announce_first_compile()
        if render_mode == "depth_array" and not c.observe_depth:
            raise ValueError("render_mode='depth_array' renders the camera's depth frame: it needs observe_depth=true")
        self.articulated = c.move_kind != "rigid"
        self.model = build_model(SceneConfig(articulated=self.articulated))
        self.data = mujoco.MjData(self.model)
        self.loop = ControlLoop(self.model, self.data, control_hz=c.control_hz)
        self.loop.protective_stop = ProtectiveStop(self.model, self.loop.index, c.safety_force_n)
        self.control_dt = self.loop.control_dt
        self._probe_site = self.model.site("probe").id
        self._phantom_body = self.model.body("phantom").id
        self._aruco = self.model.body("aruco").id
        self._mocap = int(self.model.body("phantom").mocapid[0])
        self._forearm = None  # (body id, mocap id, the elbow, the heightfields' cutter) of an articulated arm
        self._rest_markers = None
        self._cut_for = None  # the bend the heightfields were last cut for
        self._marker_sites = None
        if self.articulated:
            from russ_sim.scene.articulated import FOREARM_BODY, ArmJoint, CutHeightfields

            fa = self.model.body(FOREARM_BODY)
            self._forearm = (fa.id, int(fa.mocapid[0]), ArmJoint(), CutHeightfields(self.model))
        self._joint_qpos = np.array([self.model.joint(f"joint{i}").qposadr[0] for i in range(1, 8)])
        self._joint_dof = np.array([self.model.joint(f"joint{i}").dofadr[0] for i in range(1, 8)])
        self.camera = None
        if c.observe_rgb or c.observe_depth:
            self.camera = RGBDCamera(self.model, CameraConfig(
                width=c.camera_width, height=c.camera_height, fps=c.control_hz / c.camera_every,
                depth_noise=c.depth_noise, **camera_errors(c)))
        self.still_camera = None
        if c.still_every:
            self.still_camera = RGBDCamera(self.model, CameraConfig(
                width=c.still_width, height=c.still_width * 3 // 4, depth_noise=c.depth_noise, **camera_errors(c)))
        # ultrasound first: when both tick, its shorter period's frame is queued first. Without
        # the B-mode observation nothing renders: vessel_in_view comes from the geometry.
        self._streams = tuple(k for k, on in (("us", c.observe_bmode), ("camera", self.camera is not None),
                                              ("still", self.still_camera is not None)) if on)
        self._every = {"camera": c.camera_every, "still": c.still_every, "us": c.ultrasound_every}
        self._snapshots: dict[str, mujoco.MjData] = {}  # stream: the state its in-process delayed frame renders
        self._pending: dict = {}  # stream: its exposed frame (in-process) or None (in the sensor process)
        self._server = None
        self.ultrasound = UltrasoundProbe(self.model, UltrasoundConfig(fps=c.control_hz / c.ultrasound_every))
        self._viewer = None
        # a daemonic process (e.g. an AsyncVectorEnv worker) may not start one: in-process then
        if c.sensor_process and not mp.current_process().daemon:
            try:
                self._start_server()
            except BaseException:
                self.close()  # the cameras' GL contexts; the server released its own blocks
                raise
        self.observation_space = self._make_observation_space()
        self.action_space = self._make_action_space()
        offset = probe_calibration_offset(c)
        self._tool_offset = offset if np.any(offset) else None  # None: an exact probe calibration
        # The robot's encoders read the true angles plus offsets, and its kinematics runs on
        # what they read and on its model's link geometry (a shadow model); None: exact.
        kin = RobotKinematics(self.model, joint_offsets(c), link_errors(c))
        self._joint_offsets = kin.joint_offsets
        self._believed = None if kin.exact else kin
        if self._believed is not None:  # its wrench estimate maps the torques with its own Jacobian
            site = self._probe_site
            self.loop.wrench_kinematics = lambda d: kin.site_jacobian(d, site)
        self._needs_reset = True
        self._moves: list[PhantomMove] = []
        self._initial = PlanarPose(0.0, 0.0, 0.0)

    # --- spaces ---------------------------------------------------------------------

    def _make_observation_space(self) -> spaces.Dict:
        c = self.config
        jr = self.model.jnt_range[[self.model.joint(f"joint{i}").id for i in range(1, 8)]]
        keys: dict[str, spaces.Space] = {}
        if c.observe_rgb:
            keys["rgb"] = spaces.Box(0, 255, (c.camera_height, c.camera_width, 3), np.uint8)
        if c.observe_depth:
            keys["depth"] = spaces.Box(0.0, 10.0, (c.camera_height, c.camera_width), np.float32)
        if c.observe_bmode:
            u = self.ultrasound.config
            keys["bmode"] = spaces.Box(0, 255, (u.height, u.width), np.uint8)
        keys["probe_pose"] = spaces.Box(-2.0, 2.0, (7,), np.float64)
        keys["wrench"] = spaces.Box(-1e4, 1e4, (6,), np.float64)
        keys["joint_pos"] = spaces.Box(jr[:, 0] - 0.1, jr[:, 1] + 0.1, (7,), np.float64)
        keys["joint_vel"] = spaces.Box(-20.0, 20.0, (7,), np.float64)
        keys["time"] = spaces.Box(0.0, c.episode_s + 1.0, (1,), np.float64)  # sim time, s
        return spaces.Dict(keys)

    def _make_action_space(self) -> spaces.Box:
        c = self.config
        if c.action_mode == "delta":
            # normalised increments of [position (3), rotation vector (3), force]; clipped to ±1
            # (float32, as RL libraries expect)
            return spaces.Box(-1.0, 1.0, (7,), np.float32)
        low = np.concatenate([WORKSPACE_LOW, [-np.pi] * 3, [0.0]])
        high = np.concatenate([WORKSPACE_HIGH, [np.pi] * 3, [c.max_force_n]])
        return spaces.Box(low, high, (7,), np.float64)

    # --- state readers --------------------------------------------------------------

    def _kinematic_probe(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation) of the probe site by the robot's own kinematics: forward
        kinematics of the joint angles its encoders read (true + offsets) on its model's links."""
        if self._believed is None:
            return self.data.site_xpos[self._probe_site].copy(), self.data.site_xmat[self._probe_site].reshape(3, 3).copy()
        return self._believed.site_pose(self.data, self._probe_site)

    def probe_pose(self) -> np.ndarray:
        """(7,) probe position (m) and quaternion wxyz in {b}, from the robot's kinematics and
        its probe calibration (with their errors, `true_probe_pose` differs)."""
        if self._tool_offset is None and self._believed is None:
            return self.true_probe_pose()
        p, R = self._kinematic_probe()
        if self._tool_offset is not None:
            p = p + R @ self._tool_offset
        return np.concatenate([p, mat_to_quat(R)])

    def true_probe_pose(self) -> np.ndarray:
        """Ground truth (7,) pose of the probe in {b}."""
        return np.concatenate([self.data.site_xpos[self._probe_site],
                               mat_to_quat(self.data.site_xmat[self._probe_site].reshape(3, 3))])

    def _true_target(self, target: Target) -> Target:
        """The controller's target for the true probe frame: the robot commands the frame of
        its probe calibration, so the true probe goes to the target less the offset; with
        joint offsets, it goes where the robot's kinematics puts the target, i.e. the target
        composed with the true probe's pose in the believed one (at the current angles: the
        controller's equilibrium is where the believed pose meets the target)."""
        if self._tool_offset is None and self._believed is None:
            return target
        R_t = quat_to_mat(target.quat)
        if self._believed is None:
            return target._replace(position=target.position - R_t @ self._tool_offset)
        p_b, R_b = self._kinematic_probe()
        if self._tool_offset is not None:
            p_b = p_b + R_b @ self._tool_offset
        p_true = self.data.site_xpos[self._probe_site]
        R_true = self.data.site_xmat[self._probe_site].reshape(3, 3)
        R_e = R_b.T @ R_true  # the true probe frame in the believed one
        p_e = R_b.T @ (p_true - p_b)
        return target._replace(position=target.position + R_t @ p_e, quat=mat_to_quat(R_t @ R_e))

    def phantom_pose(self) -> np.ndarray:
        """Ground truth (7,) pose of the phantom body in {b}."""
        return np.concatenate([self.data.xpos[self._phantom_body], self.data.xquat[self._phantom_body]])

    @property
    def camera_intrinsics(self) -> np.ndarray | None:
        """The camera's factory intrinsics (a sensor spec, not ground truth of the scene)."""
        return None if self.camera is None else self.camera.K.copy()

    # --- gym API --------------------------------------------------------------------

    def _start_server(self) -> None:
        from russ_sim.sensors.server import SensorServer

        cam, still = (None if x is None else x.config for x in (self.camera, self.still_camera))
        self._server = SensorServer(cam, still, self.ultrasound.config, self.config.ground_truth_masks,
                                    None if self.camera is None else self.camera.K,
                                    None if self.still_camera is None else self.still_camera.K,
                                    scene=SceneConfig(articulated=self.articulated))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._server is not None and not self._server.alive:
            # the sensor process died (SensorProcessError in a step): its frames are lost
            dead, self._server = self._server, None
            dead.close()
            for stream in [s for s in self._pending if self._remote_stream(s)]:
                del self._pending[stream]
            try:
                self._start_server()
            except BaseException:
                self._server = dead  # still not alive: the next reset tries again
                raise
        super().reset(seed=seed)
        m, d, c = self.model, self.data, self.config
        reset_to_home(m, d)
        if c.start_parked:
            park_robot(m, d)
        pos0 = m.body_pos[self._phantom_body].copy()
        yaw0 = 2.0 * np.arctan2(m.body_quat[self._phantom_body][3], m.body_quat[self._phantom_body][0])
        rng = self.np_random
        jitter = rng.uniform(-c.initial_jitter_m, c.initial_jitter_m, 2) if c.initial_jitter_m > 0 else np.zeros(2)
        dyaw = np.radians(rng.uniform(-c.initial_jitter_deg, c.initial_jitter_deg)) if c.initial_jitter_deg > 0 else 0.0
        self._z_phantom = float(pos0[2])
        self.floor_z = self._z_phantom + FLOOR_MARGIN_M  # the board's top (phantom origin) + margin
        self._initial = PlanarPose(float(pos0[0] + jitter[0]), float(pos0[1] + jitter[1]), float(yaw0 + dyaw))
        self._moves = sample_moves(rng, c, self._initial)
        self._set_phantom(self._initial, Articulation())
        mujoco.mj_forward(m, d)
        self.loop.reset()
        self.loop.before_physics_step = self._physics_hook if self._moves else None
        # the torque sensors' noise: its own stream, seeded from the episode's (drawn only when on)
        self.loop.torque_sensor_error = None
        if resolved(c, "torque_offset_nm") or resolved(c, "torque_noise_nm"):
            self.loop.torque_sensor_error = torque_sensor_error(c, np.random.default_rng(int(rng.integers(2**63))))
        self._steps = 0
        self._bframe = None
        self._frame = None
        self._still = None
        self._masks = None
        self._last_progress_x = None
        self._vessel_in_view = False
        # hold the pose the robot is in until the first action
        pose = self.probe_pose()
        self._hold = Target(pose[:3].copy(), pose[3:].copy(), 0.0)
        self._last_target = self._hold
        self.loop.step(self._true_target(self._hold), 1)
        self._steps = 1
        self._sense(force=True)
        self._needs_reset = False
        obs = self._observation()
        return obs, self._info(reward_terms={k: 0.0 for k in ("visibility", "progress", "force", "safety")})

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset() first")
        gains = self.loop.gains
        touching = self.loop.last is not None and self.loop.last.wrench.contact_force > gains.contact_threshold
        # the command stays the caller's (delta actions add to it); the controller gets it made safe
        self._last_target = self._target_from_action(action)
        safe = safe_target(self._last_target, self.floor_z, gains, touching)
        step = self.loop.step(self._true_target(safe.target), 1)
        self._steps += 1
        self._sense()
        contact = float(np.linalg.norm(probe_contact_wrench(self.model, self.data)))
        stop = self.loop.protective_stop
        terms = self._reward_terms(contact, step.control)
        reward = float(sum(self.config.reward_weights.get(k, 0.0) * v for k, v in terms.items()))
        terminated = stop.tripped or contact > self.config.safety_force_n
        truncated = self.data.time >= self.config.episode_s - 1e-9
        self._needs_reset = terminated or truncated
        info = self._info(reward_terms=terms, contact=contact)
        info["safety_stop"] = bool(terminated)
        info["protective_stop"] = stop.tripped  # the braking law took over within a physics step
        info["peak_contact_force"] = stop.peak_n  # N, normal force, max over this step's physics steps
        info["target_clipped"] = safe.clipped  # lifted out of the floor zone (control/safety.py)
        return self._observation(), reward, bool(terminated), bool(truncated), info

    # --- internals ------------------------------------------------------------------

    def _set_phantom(self, pose: PlanarPose, bend: Articulation) -> None:
        self._place(self.data.mocap_pos, self.data.mocap_quat, pose, bend)
        if self._forearm is not None and bend != self._cut_for:
            self._forearm[3].update(self.data)  # the parts' heightfields onto the bent skin
            self._cut_for = bend

    def _place(self, mocap_pos: np.ndarray, mocap_quat: np.ndarray, pose: PlanarPose, bend: Articulation) -> None:
        """Write the phantom's (and the forearm's) mocap poses for a board pose and a bend."""
        mocap_pos[self._mocap] = (pose.x, pose.y, self._z_phantom)
        mocap_quat[self._mocap] = yaw_quat(pose.yaw)
        if self._forearm is not None:
            from russ_sim.scene.articulated import forearm_mocap_pose

            _, mid, joint, _ = self._forearm
            mocap_pos[mid], mocap_quat[mid] = forearm_mocap_pose(
                mocap_pos[self._mocap], mocap_quat[self._mocap], joint.forearm_transform(bend))

    def _physics_hook(self, d: mujoco.MjData) -> None:
        t = d.time + self.model.opt.timestep
        pose, _ = pose_at(self._moves, self._initial, t)
        self._set_phantom(pose, bend_at(self._moves, t))

    def bend(self) -> Articulation:
        """Ground truth: the arm's articulation now (rest for the rigid arm)."""
        return bend_at(self._moves, float(self.data.time))

    def part_markers(self) -> np.ndarray:
        """Ground truth (2, 3): the upper arm's and the forearm's markers in {b} (sites on
        the skin over the artery, 150 mm either side of the elbow; russ_sim.scene.articulated),
        each carried by its part (in the rigid scene, both by the phantom)."""
        from russ_sim.scene.articulated import PART_MARKER_X, part_marker_rest

        if self._forearm is not None:
            if self._marker_sites is None:
                self._marker_sites = [self.model.site(n).id for n in ("upper_arm_marker", "forearm_marker")]
            return self.data.site_xpos[self._marker_sites].copy()
        if self._rest_markers is None:
            self._rest_markers = np.array([part_marker_rest(-PART_MARKER_X), part_marker_rest(PART_MARKER_X)])
        R = self.data.xmat[self._phantom_body].reshape(3, 3)
        return self._rest_markers @ R.T + self.data.xpos[self._phantom_body]

    def forearm_pose(self) -> np.ndarray:
        """Ground truth (7,) pose of the forearm in {b}: of its body in the articulated
        scene, of the phantom in the rigid one (the forearm moves with it)."""
        if self._forearm is None:
            return self.phantom_pose()
        bid = self._forearm[0]
        return np.concatenate([self.data.xpos[bid], self.data.xquat[bid]])

    def phantom_moving(self) -> bool:
        return pose_at(self._moves, self._initial, self.data.time)[1]

    def _target_from_action(self, action) -> Target:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(f"action must have 7 numbers [x, y, z, rx, ry, rz, force], got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        c = self.config
        if c.action_mode == "delta":
            a = np.clip(a, -1.0, 1.0)  # the delta space documents clipping
            prev = self._last_target
            pos = prev.position + c.delta_translation_m * a[:3]
            dq = rotvec_to_quat(c.delta_rotation_rad * a[3:6])
            quat = np.empty(4)
            mujoco.mju_mulQuat(quat, dq, prev.quat)
            force = float(np.clip(prev.force + c.delta_force_n * a[6], 0.0, c.max_force_n))
            pos = np.clip(pos, WORKSPACE_LOW, WORKSPACE_HIGH)
            return Target(pos, quat, force)
        if not self.action_space.contains(a):
            low, high = self.action_space.low, self.action_space.high
            bad = [i for i in range(7) if not low[i] <= a[i] <= high[i]]
            raise ValueError(f"action outside the action space at index {bad}: {a[bad]} not in "
                             f"[{low[bad]}, {high[bad]}] (position m in {{b}}, rotation vector rad, force N)")
        return Target(a[:3].copy(), rotvec_to_quat(a[3:6]), float(a[6]))

    def _sense(self, force: bool = False) -> None:
        """Sensor frames for this step. Latency 0: each sensor that ticks now renders the
        state now. Latency 1: a sensor that ticks now delivers the frame it exposed one
        period ago (rendered meanwhile: in the sensor process, or in-process at exposure)
        and exposes the next. At reset (force) every sensor renders the reset state at
        once, and (latency 1) exposes it again for its first delivery. Without the B-mode
        stream, vessel_in_view is the geometric test at the ultrasound's rate."""
        c = self.config
        self._still = None
        if not c.observe_bmode and (force or self._steps % c.ultrasound_every == 0):
            self._vessel_in_view = self.ultrasound.vessel_in_view(self.data)
        for stream in self._streams:
            if force:
                if stream in self._pending:
                    self._take(stream)  # a frame of the last episode: dropped
                self._apply(stream, self._render_now(stream))
                if c.sensor_latency_frames:
                    self._expose(stream)
                continue
            if self._steps % self._every[stream]:
                continue
            if c.sensor_latency_frames == 0:
                self._apply(stream, self._render_now(stream))
                continue
            if stream in self._pending:
                self._apply(stream, self._take(stream))
            self._expose(stream)

    def _seed(self, stream: str) -> int:
        return int(self.np_random.integers(2**63)) if stream != "us" else 0  # drawn here, in order

    def _remote(self, stream: str) -> bool:
        return self._server is not None and self._remote_stream(stream)

    @staticmethod
    def _remote_stream(stream: str) -> bool:
        # the still (1 Hz) renders here: the sensor process has the larger share already
        return stream != "still"

    def _render_now(self, stream: str):
        if self.config.sensor_latency_frames == 0:
            return self._render(stream, self.data, self.np_random)
        if self._remote(stream):
            self._server.submit(stream, self._state(), self._seed(stream))
            return self._server.collect(stream)
        return self._render_snapshot(stream, self._seed(stream))

    def _expose(self, stream: str) -> None:
        if self._remote(stream):
            self._server.submit(stream, self._state(), self._seed(stream))
            self._pending[stream] = None
        else:
            self._pending[stream] = self._render_snapshot(stream, self._seed(stream))

    def _render_snapshot(self, stream: str, seed: int):
        """In-process delayed frame: the positions of this instant, computed from the state as
        the sensor process does (mj_step leaves data's kinematics at the start of its step),
        and the frame's own noise generator."""
        snap = self._snapshots.get(stream)
        if snap is None:
            snap = self._snapshots[stream] = mujoco.MjData(self.model)
        mujoco.mj_copyData(snap, self.model, self.data)
        mujoco.mj_kinematics(self.model, snap)
        mujoco.mj_camlight(self.model, snap)
        return self._render(stream, snap, np.random.default_rng(seed))

    def _take(self, stream: str):
        frame = self._pending.pop(stream)
        return self._server.collect(stream) if self._remote(stream) else frame

    def _render(self, stream: str, data: mujoco.MjData, rng: np.random.Generator):
        if stream == "us":
            return self.ultrasound.render(data)
        start = self._exposure_start(float(data.time))
        if stream == "camera":
            return self.camera.capture(data, rng, segmentation=self.config.ground_truth_masks, exposure_start=start)
        return self.still_camera.capture(data, rng, exposure_start=start)

    def _exposure_start(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The mocap poses at the start of a colour exposure ending at `t`, if the phantom
        moved during it (None: it stood still, or the exposure is instantaneous)."""
        T = 1e-3 * resolved(self.config, "rgb_exposure_ms")
        if T <= 0 or not self._moves:
            return None
        p0, _ = pose_at(self._moves, self._initial, t - T)
        b0 = bend_at(self._moves, t - T)
        if p0 == pose_at(self._moves, self._initial, t)[0] and b0 == bend_at(self._moves, t):
            return None
        pos, quat = self.data.mocap_pos.copy(), self.data.mocap_quat.copy()
        self._place(pos, quat, p0, b0)
        return pos, quat

    def _state(self) -> tuple:
        d = self.data
        return (float(d.time), d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(), self._exposure_start(float(d.time)))

    def _apply(self, stream: str, frame) -> None:
        """Make `frame` the stream's current frame (what the observation and info show)."""
        if stream == "still":
            self._still = frame
        elif stream == "camera":
            self._frame = frame
            if self.config.ground_truth_masks:
                from russ_sim.sensors.camera import SEG_CLASSES

                seg = frame.segmentation
                self._masks = (seg == SEG_CLASSES["arm"], seg == SEG_CLASSES["robot"])
        else:
            self._bframe = frame
            m = frame.vessel_mask
            cols = np.nonzero(m.any(axis=0))[0]
            rows = np.nonzero(m.any(axis=1))[0]
            # wholly in view: clear of the image's sides and bottom, and the scanlines across
            # it and either side coupled (not cut off by an uncoupled scanline)
            self._vessel_in_view = bool(
                cols.size and cols[0] > 2 and cols[-1] < m.shape[1] - 3 and rows[-1] < m.shape[0] - 3
                and frame.coupled[cols[0] - 1:cols[-1] + 2].all())

    def _observation(self) -> dict:
        c = self.config
        obs: dict[str, np.ndarray] = {}
        # copies: a caller may keep (or write into) what it was given
        if c.observe_rgb:
            obs["rgb"] = self._frame.rgb.copy()
        if c.observe_depth:
            obs["depth"] = self._frame.depth.copy()
        if c.observe_bmode:
            obs["bmode"] = self._bframe.image.copy()
        obs["probe_pose"] = self.probe_pose()
        obs["wrench"] = self.loop.last.wrench.wrench_probe.copy()
        obs["joint_pos"] = self.data.qpos[self._joint_qpos].copy()
        if self._joint_offsets is not None:
            obs["joint_pos"] += self._joint_offsets  # what the encoders read
        obs["joint_vel"] = self.data.qvel[self._joint_dof].copy()
        obs["time"] = np.array([self.data.time])
        return obs

    def _phantom_x(self) -> float:
        """Ground truth: the probe's coordinate along the arm axis (phantom x of the rest
        arm), m."""
        R = self.data.xmat[self._phantom_body].reshape(3, 3)
        p = R.T @ (self.data.site_xpos[self._probe_site] - self.data.xpos[self._phantom_body])
        if self._forearm is not None:
            from russ_sim.phantom._articulation_kernel import rest_point

            return float(rest_point(p[0], p[1], p[2], self._forearm[2].packed(self.bend()))[0])
        return float(p[0])

    def _reward_terms(self, contact: float, control) -> dict:
        c = self.config
        touching = contact > IN_CONTACT_N
        x = self._phantom_x()
        progress = 0.0
        if self._last_progress_x is not None and touching and self._vessel_in_view:
            progress = x - self._last_progress_x
        self._last_progress_x = x
        force = (1.0 - min(1.0, abs(contact - c.target_force_n) / c.target_force_n)) if touching else 0.0
        unsafe = (contact > c.safety_force_n or self.loop.protective_stop.tripped or control.joint_limit_active
                  or control.clipped_torque)
        return {"visibility": float(self._vessel_in_view and touching), "progress": float(progress),
                "force": float(force), "safety": -1.0 if unsafe else 0.0}

    def _info(self, reward_terms: dict, contact: float | None = None) -> dict:
        if contact is None:
            contact = float(np.linalg.norm(probe_contact_wrench(self.model, self.data)))
        started = sum(1 for mv in self._moves if self.data.time >= mv.start_s)
        bend = self.bend()
        out = {
            "phantom_pose": self.phantom_pose(),
            "forearm_pose": self.forearm_pose(),
            "articulation": np.array([bend.flexion_deg, bend.rotation_deg]),  # deg: flexion, rotation
            "part_markers": self.part_markers(),
            "phantom_moving": self.phantom_moving(),
            "moves_applied": started,
            "contact_force": contact,
            "vessel_in_view": self._vessel_in_view,
            "reward_terms": dict(reward_terms),
            "sim_time": float(self.data.time),
            "marker_position": self.data.xpos[self._aruco].copy(),
        }
        if self._bframe is not None:  # the B-mode's labels (no B-mode stream: none)
            out["vessel_mask"], out["coupled"] = self._bframe.vessel_mask.copy(), self._bframe.coupled.copy()
        if self._still is not None:  # sensor data, not ground truth (see TaskConfig.still_every_s)
            out["camera_still"] = self._still._replace(K=self._still.K.copy())
        if self._masks is not None:
            out["arm_mask"], out["robot_mask"] = self._masks[0].copy(), self._masks[1].copy()
        return out

    # --- rendering ------------------------------------------------------------------

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array' or 'depth_array'")
            return None
        if self.render_mode == "depth_array":
            return None if self._frame is None else self._frame.depth.copy()
        from russ_sim.scene.render import make_renderer

        if self._viewer is None:
            self._viewer = make_renderer(self.model, 480, 640)
            self._view_cam = mujoco.MjvCamera()
            self._view_cam.lookat[:] = (0.45, 0.0, 0.15)
            self._view_cam.distance, self._view_cam.azimuth, self._view_cam.elevation = 1.5, 200.0, -25.0
            if self.articulated:
                from russ_sim.scene.articulated import bent_meshes

                self._view_bent, self._view_uploaded = bent_meshes(self.model), -1
        if self.articulated:
            self._view_bent.update(self.data)
            if self._view_uploaded != self._view_bent.version:
                self._viewer._gl_context.make_current()
                self._view_bent.upload(self._viewer._mjr_context)
                self._view_uploaded = self._view_bent.version
        self._viewer.update_scene(self.data, self._view_cam)
        img = self._viewer.render().copy()
        if self._bframe is not None:  # B-mode inset, top-right, 1/3 of the view's height
            import cv2

            h = img.shape[0] // 3
            w = int(round(h * self._bframe.image.shape[1] / self._bframe.image.shape[0]))
            inset = cv2.resize(self._bframe.image, (w, h), interpolation=cv2.INTER_AREA)
            img[4:4 + h, -w - 4:-4] = inset[..., None]
        return img

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        if self._server is not None:
            self._server.close()
            self._server = None
        for cam in (self.camera, self.still_camera):
            if cam is not None:
                cam.close()
        self.camera = self.still_camera = None
