"""MotionAwarePolicy: the paper's workflow as a state machine over observations.

    register CT→camera → plan → approach → scan with force (+ confidence correction, Eq. 4–5)
      → Dice monitor (Eq. 6) → stop (case 1: retract out of view; case 2: stay, no force)
      → wait until the arm is still (at most STILL_TIMEOUT_S) → re-register (T_mc) → e_mc check (Eq. 7, < 1 cm)
      → back to the break point → scan on … → finish (retract)

It reads only observations, the CT template (assets), the camera's intrinsics and the
hand–eye estimate it is given. Ablation switches (TaskConfig): `confidence_correction`,
`mask_backend="oracle"` and `oracle_transform` (these two read ground truth from `info`, and only
then), `fine_adjustment`. Every event is logged with its sim time.
"""

from __future__ import annotations

from collections import deque
from enum import Enum
from typing import NamedTuple

import numpy as np

from russ_sim.compounding import TrackedFrame, fine_adjustment, registration_poses, vessel_centroid_px
from russ_sim.config import TaskConfig
from russ_sim.registration.parts import FOREARM, UPPER_ARM, ct_elbow
from russ_sim.sensors.confidence import confidence_map, correction_angle
from russ_sim.transforms import invert, make_transform, mat_to_rotvec, quat_to_mat, rot_x, rotvec_to_quat

HOVER_M = 0.03  # approach / leave the skin along the normal from this far out
TRAVEL_SPEED_M_S = 0.2  # free-space moves of the probe
TRAVEL_SPEED_RAD_S = 0.8
CONTACT_N = 1.0  # estimated force above which the probe is on the skin
SETTLE_S = 0.3  # the force must stay near the target this long before the scan moves
SETTLE_TOL_N = 0.5  # |F − F_d| counted as settled (junction frames must be steady, not the landing transient)
SETTLE_MAX_S = 3.0  # start anyway after this long in contact (logged)
# The settle test reads the force estimate low-passed over this time constant (ours): the
# joint-torque sensors' noise (error_profile "realistic": 0.3 N per reading at the probe)
# would otherwise leave the ±SETTLE_TOL_N window every few readings and the scan never start.
FORCE_FILTER_S = 0.1
STILL_S = 1.0  # the arm must look still for this long before re-registration
# Longest wait for a still arm (ours): past it the arm is re-registered as it is, and the
# e_mc check (Eq. 7) decides whether the sweep may resume; a monitor that never settles
# must not hold the robot forever.
STILL_TIMEOUT_S = 10.0
ONSET_MARGIN_S = 0.4  # frames this much older than the trigger's onset estimate are dropped too
FRAME_STEP_M = 0.0005  # tracked frames kept every 0.5 mm of probe travel
FRAME_STRIDE = 2  # tracked images kept at 0.2 mm per pixel
MARKER_WAIT_S = 3.0  # longest wait for a full-resolution still to read the marker
# a re-registration that moves the break point less than this found no move (the trigger
# catches 5 mm / 3°): a false alarm
FALSE_ALARM_M, FALSE_ALARM_DEG = 0.002, 1.0
# A re-registration that fails on what fresh depth can change (residual, overlap, an
# ambiguous slide along the arm) is retried on newly averaged frames this many times;
# then the sweep ends with the failure named (never a resume on a doubtful transform).
MAX_RECAPTURES = 2
RECAPTURE_FAILURES = ("residual", "overlap", "ambiguous-axis", "no-hypothesis")
# The pipeline's bend zone over the elbow (motion_model='parts'): the registration leaves
# it out of the part fits, the path blends between the parts over it (ours)
PATH_BLEND_M = 0.025
RETURN_CLEARANCE_M = 0.05  # the probe's face keeps this far from the seen arm on its way back ...
RETURN_APPROACH_M = 0.06  # ... but near its start and its hover pose
RETURN_HEIGHT_M = 0.10  # a move around the arm passes this high above its highest point
# the arm's cloud keeps points up to this above the board with motion_model='parts': the
# forearm flexed 40° (the twin's limit) rises to 0.22 m (0.25 m · sin 40° + its 0.06 m)
BENT_ARM_MAX_HEIGHT_M = 0.25
RESUME_BLEND_M = 0.005  # after a move, the scan blends from the break pose into the plan over this path length


class Phase(Enum):
    REGISTER = "register"
    APPROACH = "approach"
    DESCEND = "descend"
    SCAN = "scan"
    STOPPED = "stopped"
    RETRACT = "retract"
    WAIT_STILL = "wait_still"
    REREGISTER = "reregister"
    RETURN = "return"
    FINISH = "finish"
    DONE = "done"


SEGMENT_NEXT = {Phase.APPROACH: Phase.DESCEND, Phase.RETURN: Phase.DESCEND, Phase.FINISH: Phase.DONE}


class Event(NamedTuple):
    time: float
    kind: str
    detail: dict


def _slerp_R(Ra: np.ndarray, Rb: np.ndarray, u: float) -> np.ndarray:
    dR = Ra.T @ Rb
    return Ra @ quat_to_mat(rotvec_to_quat(u * mat_to_rotvec(dR)))


class Segment:
    """A free-space move of the probe target at bounded speed, interpolated in cylindrical
    coordinates about the robot's base axis: radius, azimuth and height each go straight
    from start to end, so the path never swings in near the base, where a straight line
    between two far-apart poses (the parked pose and the phantom) needs more elbow than
    joint 4 has."""

    def __init__(self, p0, R0, p1, R1, t0):
        self.p0, self.R0, self.p1, self.R1, self.t0 = p0, R0, p1, R1, t0
        self.c0, self.c1 = _cylindrical(p0), _cylindrical(p1)
        self.c1[1] = self.c0[1] + (self.c1[1] - self.c0[1] + np.pi) % (2 * np.pi) - np.pi  # the short way round
        dr, dphi, dz = self.c1 - self.c0
        length = np.sqrt(dr ** 2 + (0.5 * (self.c0[0] + self.c1[0]) * dphi) ** 2 + dz ** 2)
        ang = np.linalg.norm(mat_to_rotvec(R0.T @ R1))
        self.duration = max(length / TRAVEL_SPEED_M_S, ang / TRAVEL_SPEED_RAD_S, 0.05)

    def at(self, t):
        u = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        u = u * u * (3 - 2 * u)  # smoothstep: no velocity jump at either end
        r, phi, z = self.c0 + u * (self.c1 - self.c0)
        p = self.p1 if u >= 1.0 else np.array([r * np.cos(phi), r * np.sin(phi), z])
        return p, _slerp_R(self.R0, self.R1, u), u >= 1.0


class SegmentChain:
    """Segments one after the other (Segment's interface): a move around an obstacle."""

    def __init__(self, segments: list[Segment]):
        self.segments = segments
        self.duration = sum(sg.duration for sg in segments)

    def at(self, t):
        for sg in self.segments[:-1]:
            if t < sg.t0 + sg.duration:
                p, R, _ = sg.at(t)
                return p, R, False
        return self.segments[-1].at(t)


def clear_of(points: np.ndarray | None, p0, R0, p1, R1, t0, clearance: float):
    """A move from (p0, R0) to (p1, R1) that keeps the probe's face `clearance` from the
    arm (points, {b}) away from its ends (RETURN_APPROACH_M from either: a probe held on
    the skin leaves it, and the last stretch is the landing's): the straight Segment
    where it does; else up to RETURN_HEIGHT_M above the arm's highest point, across, and
    down (ours: a bent forearm may rise into the way; the impedance law lags its target
    by up to ~6 cm in a fast move)."""
    direct = Segment(p0, R0, p1, R1, t0)
    if points is None or not len(points):
        return direct
    from scipy.spatial import cKDTree

    samples = np.array([direct.at(t0 + u * direct.duration)[0] for u in np.linspace(0.0, 1.0, 60)])
    far = (np.linalg.norm(samples - p0, axis=1) > RETURN_APPROACH_M) & (np.linalg.norm(samples - p1, axis=1) > RETURN_APPROACH_M)
    samples = samples[far]
    if not len(samples) or cKDTree(points).query(samples)[0].min() >= clearance:
        return direct
    z = max(float(points[:, 2].max()) + RETURN_HEIGHT_M, p0[2], p1[2])
    up0, up1 = np.array([*p0[:2], z]), np.array([*p1[:2], z])
    a = Segment(p0, R0, up0, R0, t0)
    b = Segment(up0, R0, up1, R1, t0 + a.duration)
    c = Segment(up1, R1, p1, R1, t0 + a.duration + b.duration)
    return SegmentChain([a, b, c])


def _cylindrical(p) -> np.ndarray:
    return np.array([np.hypot(p[0], p[1]), np.arctan2(p[1], p[0]), p[2]])


def trigger_config(config: TaskConfig, control_dt: float):
    """The Dice monitor's settings for the task (MotionTriggerConfig)."""
    from russ_sim.perception import MotionTriggerConfig

    fps = 1.0 / (config.camera_every * control_dt)
    # A stop needs ~0.06 s of low scores (>= 2 frames). The robot's mask is grown by 5 % of
    # the width, and a slice is scored only when half its reference is visible: the arm
    # net's edge next to the probe moves with the robot (over 20 whole episodes the lowest
    # still slice score rose from 0.94 to 0.984 with both, recorded masks replayed; the
    # slice score is the second-lowest slice for the same reason, slices_below). That
    # headroom lets the slice threshold sit at 0.98 (TaskConfig.dice_slice_threshold),
    # above T_dice: a slow move's first millimetres lower an end slice only a little, and
    # at 0.95 the slowest moves were seen 0.5 s after they began, at 0.98 within 0.35 s.
    # The trigger's 3-frame average is tuned at 30 fps (0.1 s); keep it at ~0.1 s.
    # trigger_mode "global": the paper's plain rule, Eq. 6 on the whole mask of single frames
    plain = config.trigger_mode == "global"
    return MotionTriggerConfig(
        lag_frames=config.dice_lag_frames, threshold=config.dice_threshold, mode=config.trigger_mode,
        slice_threshold=config.dice_slice_threshold, visible_fill=0.5,
        consecutive=max(2, round(0.06 * fps)), robot_margin=0.05,
        average_frames=1 if plain else max(1, round(0.1 * fps)))


class MotionAwarePolicy:
    """Callable policy: `act(obs, info=None) -> action` (absolute mode of ScanEnv).

    K: camera intrinsics; T_base_camera: the hand–eye estimate; segmenter: callable RGB →
    arm mask with `masks()` (perception backends); vessel_segmenter: B-mode → vessel mask
    (for the stitching centroids and the volume; None: frames carry no vessel mask).
    """

    def __init__(self, config: TaskConfig, K: np.ndarray, T_base_camera: np.ndarray, segmenter,
                 vessel_segmenter=None, control_dt: float = 0.01) -> None:
        from russ_sim.perception import MotionTrigger
        from russ_sim.registration import artery_template, skin_template

        self.config = config
        self.K = np.asarray(K, float)
        self.T_base_camera = np.asarray(T_base_camera, float)
        self.segmenter = segmenter
        self.vessel_segmenter = vessel_segmenter
        self.dt = control_dt
        self.skin_template = skin_template()
        self.artery_template = artery_template()
        # The elbow, from the CT's bones (the template's anatomy): where the arm may bend
        self.elbow_station, self.elbow_centre = ct_elbow()
        self._template_parts = np.where(self.skin_template.points[:, 0] < self.elbow_station, UPPER_ARM, FOREARM)
        # each part's own template: a start for the part-wise registration where the whole
        # arm's no longer matches the bent cloud
        from russ_sim.registration.clouds import TemplateCloud

        self._part_templates = [TemplateCloud(self.skin_template.points[self._template_parts == k],
                                              self.skin_template.normals[self._template_parts == k])
                                for k in (UPPER_ARM, FOREARM)]
        self._trigger_config = trigger_config(config, control_dt)
        self.trigger = MotionTrigger(segmenter, self._trigger_config)
        # Eq. 6 on the whole mask only: used once a stop turned out to be a false alarm
        # (re-registration found no move)
        from dataclasses import replace

        self._trigger_global = MotionTrigger(segmenter, replace(self._trigger_config, mode="global"))
        if config.confidence_correction:
            # Load the compiled solver and allocate its workspace for the default frame now,
            # not at the first correction of the scan (~1.4 s once, measured in the main job).
            from russ_sim.sensors.ultrasound import UltrasoundConfig

            us = UltrasoundConfig()
            confidence_map(np.repeat(np.linspace(255.0, 0.0, us.height)[:, None], us.width, axis=1))
        self.reset()

    # --- bookkeeping ----------------------------------------------------------------

    def reset(self) -> None:
        self.phase = Phase.REGISTER
        self.events: list[Event] = []
        # the tracked frames; their vessel masks are made after the loop (finish_frames)
        self.frames: list[TrackedFrame] = []
        self.frame_s: list[float] = []  # arc length of the plan at each tracked frame
        self._unsegmented: list[tuple[int, np.ndarray]] = []  # (frame index, full B-mode) awaiting a vessel mask
        self.sweep = 0
        self.trajectory = None
        self.roll = None  # per-pose in-plane corrections (rad), Eq. 5
        self.s = 0.0  # arc length along the trajectory (m)
        self.T_base_ct = None
        self.T_mc_list: list[np.ndarray] = []
        # where the arm is believed to be after each registration (ArmPose: rigid, or bent at
        # the elbow with motion_model='parts'); [0] the initial registration's
        self.beliefs: list = []
        self.belief_since: list[float] = []  # sim time each of beliefs took effect
        self.reregistrations: list = []  # (time, ArmPose, accepted) of every re-registration's estimate
        self._plan_ct = None  # the planned path on the rest arm, CT frame
        self.marker_before = None
        self.e_mc_list: list[float] = []
        self.resumed: list[bool] = []
        self.corrections = 0
        self.dice_log: list[tuple[float, float, float]] = []  # (time, whole-mask C_d, slice score) while scanning
        self.sweep_complete = False
        self._segment: Segment | None = None
        self._target = None  # (p, R, force)
        self._home = None
        self._last_conf_t = -1e9
        self._phase_t = 0.0
        self._contact_since = self._settled_since = None
        self._force_filtered = None
        self._still_since = None
        self._last_frame_pos = None
        self.planned_length = 0.0
        self._s_end = np.inf  # arc length where this sweep ends (the path trimmed to the robot's reach)
        self._whole_mask_only = False  # after a false alarm only Eq. 6 on the whole mask stops the robot
        self.failure: str | None = None
        self._pending_T_mc = None
        self._resume_pose = None
        self._break_pose = None
        self._sweep_start = None  # pose the current sweep began at
        self._depths: list[np.ndarray] = []  # depth frames of this phase, for the registration cloud
        self._roll_history: list[tuple[float, np.ndarray]] = []  # (time, roll before) of each correction
        self._now = 0.0
        # the probe poses of the last observations, back to a delayed B-mode's exposure
        self._poses: deque = deque(maxlen=self.config.sensor_latency_frames * self.config.ultrasound_every + 1)
        self._reset_triggers()

    def log(self, t: float, kind: str, **detail) -> None:
        self.events.append(Event(float(t), kind, detail))

    def _reset_triggers(self) -> None:
        self.trigger.reset()
        self._trigger_global.reset()

    def _enter(self, phase: Phase, t: float, **detail) -> None:
        self.phase = phase
        self._phase_t = t
        self._contact_since = self._settled_since = None  # the descent's settling clocks
        self._force_filtered = None
        self._depths = []
        self._recaptures = 0  # re-registration attempts of this phase
        if phase is Phase.DESCEND:
            # Eq. 6 compares frames of this scan only: masks from before the robot left and
            # came back (other occlusion, other light on the arm) are no reference.
            self._reset_triggers()
        self.log(t, phase.value, **detail)

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    # --- sensing helpers -------------------------------------------------------------

    def _step_index(self, t: float) -> int:
        return int(round(t / self.dt))

    def _new_camera_frame(self, t: float) -> bool:
        return self._step_index(t) % self.config.camera_every == 0

    def _new_us_frame(self, t: float) -> bool:
        return self._step_index(t) % self.config.ultrasound_every == 0

    def _arm_masks(self, obs, info):
        if self.config.mask_backend == "oracle":
            if info is None or "arm_mask" not in info:
                raise ValueError("mask_backend 'oracle' needs info['arm_mask'] (ground truth) from the env")
            return info["arm_mask"], info.get("robot_mask")
        m = self.segmenter.masks(obs["rgb"]) if hasattr(self.segmenter, "masks") else (self.segmenter(obs["rgb"]), None)
        return m[0], m[1]

    def _collect_depth(self, obs, t) -> bool:
        """Keep this camera frame's depth; True once the phase holds `registration_frames`
        (the scene is still in the phases that register: averaging cuts the depth noise)."""
        if self._new_camera_frame(t):
            self._depths.append(np.array(obs["depth"], dtype=np.float32))
            del self._depths[:-self.config.registration_frames]
        return len(self._depths) >= self.config.registration_frames

    def _cloud(self, obs, info):
        from russ_sim.registration import average_depth, camera_cloud

        arm, _ = self._arm_masks(obs, info)
        depth = average_depth(self._depths) if self._depths else obs["depth"]
        if self.config.motion_model == "parts":  # a bent forearm rises above the rigid arm's 0.1 m
            from russ_sim.registration.clouds import CameraCloudConfig

            return camera_cloud(depth, self.K, np.asarray(arm, bool), self.T_base_camera,
                                CameraCloudConfig(max_height=BENT_ARM_MAX_HEIGHT_M))
        return camera_cloud(depth, self.K, np.asarray(arm, bool), self.T_base_camera)

    def _marker(self, still, t):
        """P_ar in {b} from a full-resolution still, None if the marker is not visible."""
        from russ_sim.registration import detect_marker

        try:
            return detect_marker(still.rgb, still.depth, still.K, self.T_base_camera).position_base
        except ValueError as exc:
            self.log(t, "marker_not_found", reason=str(exc)[:120])
            return None

    # --- trajectory ------------------------------------------------------------------

    def _plan(self, T_base_ct: np.ndarray) -> None:
        from russ_sim.planning import plan_trajectory

        R, t = T_base_ct[:3, :3], T_base_ct[:3, 3]
        art = self.artery_template.points @ R.T + t
        skin = self.skin_template.points @ R.T + t
        normals = None if self.skin_template.normals is None else self.skin_template.normals @ R.T
        tr = plan_trajectory(art, skin, normals)
        c = self.config
        end = c.sweep_start_m + c.sweep_length_m if c.sweep_length_m > 0 else np.inf
        keep = (tr.arc_length >= c.sweep_start_m - 1e-9) & (tr.arc_length <= end + 1e-9)
        if keep.sum() < 2:
            raise ValueError(f"sweep_start_m={c.sweep_start_m} / sweep_length_m={c.sweep_length_m} leave no path "
                             f"(planned length {tr.arc_length[-1]:.3f} m)")
        rot = tr.rotations[keep]
        if c.plan_tilt_error_deg:  # the ablation's deliberately wrong in-plane tilt
            rot = rot @ rot_x(np.radians(c.plan_tilt_error_deg))
        tr = type(tr)(tr.positions[keep], rot, tr.normals[keep], tr.arc_length[keep] - tr.arc_length[keep][0])
        self.trajectory = tr
        from russ_sim.planning import map_trajectory

        self._plan_ct = map_trajectory(tr, invert(T_base_ct), 0)
        self.beliefs = [self._rigid_belief(T_base_ct)]
        self.belief_since = [self._now]
        self.roll = np.zeros(len(self.trajectory.positions))
        self._roll_history = []
        self.planned_length = float(self.trajectory.arc_length[-1])

    def _pose_at(self, s: float) -> tuple[np.ndarray, np.ndarray, int]:
        """Interpolated (position, rotation incl. the Eq. 5 rolls, index) at arc length s."""
        tr = self.trajectory
        s = float(np.clip(s, 0.0, tr.arc_length[-1]))
        i = int(np.clip(np.searchsorted(tr.arc_length, s, side="right") - 1, 0, len(tr.arc_length) - 2))
        u = (s - tr.arc_length[i]) / max(tr.arc_length[i + 1] - tr.arc_length[i], 1e-12)
        p = (1 - u) * tr.positions[i] + u * tr.positions[i + 1]
        Ra = tr.rotations[i] @ rot_x(self.roll[i])
        Rb = tr.rotations[i + 1] @ rot_x(self.roll[i + 1])
        return p, _slerp_R(Ra, Rb, u), i

    def _apply_correction(self, theta: float, index: int) -> None:
        """Eq. 5: spread θ_c over the next N_up poses, η_i = d²_{N_up−i+1} / Σ d²_j, d_j
        the path distance to the j-th next pose (ours), sign per correction_angle."""
        n = min(self.config.n_update, len(self.roll) - 1 - index)
        if n <= 0:
            return
        idx = np.arange(index + 1, index + 1 + n)
        d = self.trajectory.arc_length[idx] - self.s
        d2 = np.maximum(d, 1e-6) ** 2
        eta = d2[::-1] / d2.sum()  # pose i gets d²_{N_up−i+1}: the nearest the largest share
        lim = np.radians(self.config.max_roll_deg)
        self._roll_history.append((self._now, self.roll.copy()))
        self.roll[idx] = np.clip(self.roll[idx] + eta * theta, -lim, lim)

    def _revert_corrections_since(self, onset: float, t: float) -> None:
        """Undo the Eq. 5 corrections read from images taken after `onset`: they saw a
        moving phantom, and the resumed sweep would carry their roll past the break point."""
        k = next((i for i, (tc, _) in enumerate(self._roll_history) if tc > onset), None)
        if k is None:
            return
        n = len(self._roll_history) - k
        self.roll = self._roll_history[k][1]
        del self._roll_history[k:]
        self.corrections -= n
        self.log(t, "corrections_reverted", count=n, since=float(onset))

    # --- the state machine -----------------------------------------------------------

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        t = float(obs["time"][0])
        self._now = t
        pose = obs["probe_pose"]
        p_now, R_now = pose[:3], quat_to_mat(pose[3:])
        self._poses.append((p_now.copy(), R_now.copy()))  # for the pose a delayed B-mode was exposed at
        if self._home is None:
            self._home = (p_now.copy(), R_now.copy())
            self._target = (p_now.copy(), R_now.copy(), 0.0)
        force_est = max(0.0, -float(obs["wrench"][2]))
        ph = self.phase
        c = self.config

        still = None if info is None else info.get("camera_still")
        if ph is Phase.REGISTER:
            if self.T_base_ct is None and t > 0.1 and self._collect_depth(obs, t) and self._new_camera_frame(t):
                self._register_initial(obs, info, t)
            elif self.T_base_ct is not None and still is not None:
                self.marker_before = self._marker(still, t)
                self._start_approach(t)
            elif self.T_base_ct is not None and t - self._phase_t > MARKER_WAIT_S:
                self.log(t, "no_still", reason="no full-resolution still for the marker; e_mc unavailable")
                self._start_approach(t)
        elif ph in SEGMENT_NEXT:  # free-space moves: follow the segment, then the next phase
            p, R, arrived = self._segment.at(t)
            self._target = (p, R, 0.0)
            if arrived:
                self._enter(SEGMENT_NEXT[ph], t)
        elif ph is Phase.DESCEND:
            p0, R0 = self._start_pose()
            if self._new_camera_frame(t):  # Eq. 6 watches the descent too (and primes the scan's history)
                arm, robot = self._arm_masks(obs, info)
                trigger = self._trigger_global if self._whole_mask_only else self.trigger
                check = trigger.update_masks(np.asarray(arm, bool), robot)
                if check.triggered:
                    # the arm moved before the scan began: stop, re-register, and start this
                    # sweep from the same pose carried by T_mc (no frame of it was taken)
                    self._break_s, self._break_pose = self.s, make_transform(R0, p0)
                    self._stop_for_motion(t, check, p_now, R_now, phase="descend")
            if self.phase is Phase.DESCEND:
                self._descend_step(force_est, p0, R0, t)
        elif ph is Phase.SCAN:
            self._scan_step(obs, info, t, p_now, R_now)
        elif ph is Phase.STOPPED:
            if c.move_case == 1:
                up = self._target[0] + np.array([0, 0, 0.12])
                self._segment = Segment(self._target[0], self._target[1], up, self._target[1], t)
                self._retract_to_home = True
                self._enter(Phase.RETRACT, t)
            else:
                self._target = (p_now.copy(), self._target[1], 0.0)  # stay, release the force
                self._enter(Phase.WAIT_STILL, t)
                self._reset_triggers()
                self._still_since = None
        elif ph is Phase.RETRACT:
            p, R, arrived = self._segment.at(t)
            self._target = (p, R, 0.0)
            if arrived and self._retract_to_home:
                self._segment = Segment(p, R, *self._home, t)
                self._retract_to_home = False
            elif arrived:
                self._enter(Phase.WAIT_STILL, t)
                self._reset_triggers()
                self._still_since = None
        elif ph is Phase.WAIT_STILL:
            if self._new_camera_frame(t):
                arm, robot = self._arm_masks(obs, info)
                check = self.trigger.update_masks(np.asarray(arm, bool), robot)
                if np.isfinite(check.dice) and not check.below:
                    self._still_since = t if self._still_since is None else self._still_since
                elif np.isfinite(check.dice):
                    self._still_since = None
                if self._still_since is not None and t - self._still_since >= STILL_S:
                    self._enter(Phase.REREGISTER, t)
                elif t - self._phase_t >= STILL_TIMEOUT_S:
                    self.log(t, "still_timeout", waited_s=round(t - self._phase_t, 3))
                    self._enter(Phase.REREGISTER, t)
        elif ph is Phase.REREGISTER:
            if self._pending_T_mc is None and self._collect_depth(obs, t) and self._new_camera_frame(t):
                self._reregister(obs, info, t)
            elif self._pending_T_mc is not None and (still is not None or t - self._phase_t > MARKER_WAIT_S):
                self._decide_resume(t, None if still is None else self._marker(still, t))
        p, R, f = self._target
        return np.concatenate([p, mat_to_rotvec(R), [f]])

    def _descend_step(self, force_est: float, p0, R0, t: float) -> None:
        """Press at the sweep's start pose; start the scan once the filtered force has settled."""
        c = self.config
        self._target = (p0, R0, c.scan_force_n)
        a = min(1.0, self.dt / FORCE_FILTER_S)
        self._force_filtered = force_est if self._force_filtered is None else (
            self._force_filtered + a * (force_est - self._force_filtered))
        if force_est <= CONTACT_N:
            self._contact_since = None
        elif self._contact_since is None:
            self._contact_since = t
        if abs(self._force_filtered - c.scan_force_n) > SETTLE_TOL_N:
            self._settled_since = None
        elif self._settled_since is None:
            self._settled_since = t
        settled = self._settled_since is not None and t - self._settled_since >= SETTLE_S
        overdue = self._contact_since is not None and t - self._contact_since >= SETTLE_MAX_S
        if settled or overdue:
            if not settled:
                self.log(t, "unsettled_start", force_n=float(self._force_filtered))
            self._enter(Phase.SCAN, t, s=self.s, sweep=self.sweep)
            self._scan_t0 = t
            self._s0 = self.s
            self._sweep_start = make_transform(R0, p0)  # the break pose if no frame of this sweep survives

    def _register_initial(self, obs, info, t) -> None:
        from russ_sim.registration import register_ct

        try:
            cloud = self._cloud(obs, info)
        except ValueError as exc:
            self.log(t, "register_failed", reason=str(exc))
            return
        reg = register_ct(cloud, self.skin_template)
        if not reg.result.success and not self.config.oracle_transform:
            self.log(t, "register_failed", reason=getattr(reg.result, "reason", "no success"))
            return
        self.T_base_ct = reg.T_base_ct
        if self.config.oracle_transform:
            self.T_base_ct = self._true_T_base_ct(info)
        self._plan(self.T_base_ct)
        self.s = 0.0
        self._phase_t = t
        self.log(t, "registered", rmse_mm=1e3 * float(reg.result.rmse), fitness=float(reg.result.fitness),
                 path_length_mm=1e3 * self.planned_length)
        self._trim_to_reach(t)
        if self._s_end <= self.s:
            self._end_sweep(t, "path start out of the robot's reach")

    def _trim_to_reach(self, t) -> None:
        """End the sweep where the rest of the path (from s) first needs more elbow than
        joint 4 has (planning/reach.py): scanning there would ride the limit spring."""
        from russ_sim.planning import reachable

        tr = self.trajectory
        z = np.array([(R @ rot_x(r))[:, 2] for R, r in zip(tr.rotations, self.roll)])
        ok = reachable(tr.positions, z)
        i0 = int(np.clip(np.searchsorted(tr.arc_length, self.s, side="right") - 1, 0, len(ok) - 1))
        bad = np.nonzero(~ok[i0:])[0]
        if len(bad) == 0:
            self._s_end = float(tr.arc_length[-1])
            return
        j = i0 + int(bad[0])
        self._s_end = float(tr.arc_length[j - 1]) if j > i0 else self.s
        self.log(t, "path_trimmed", reason="out of the robot's reach", from_mm=1e3 * self._s_end,
                 planned_mm=1e3 * float(tr.arc_length[-1]))

    def _start_approach(self, t) -> None:
        p0, R0, _ = self._pose_at(self.s)
        hover = p0 - HOVER_M * R0[:, 2]  # back off along the beam axis
        p_now, R_now = self._target[0], self._target[1]
        self._segment = Segment(p_now, R_now, hover, R0, t)
        self._enter(Phase.APPROACH, t, s=self.s)

    def _start_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Where a sweep (re)starts: the planned pose, or after a move the break pose — the
        probe pose of the last good frame, carried by T_mc — so the first frame after the
        move images the slice the last one before it did (what Eq. 8 relies on)."""
        if self._resume_pose is not None:
            return self._resume_pose[:3, 3].copy(), self._resume_pose[:3, :3].copy()
        p0, R0, _ = self._pose_at(self.s)
        return p0, R0

    def _scan_step(self, obs, info, t, p_now, R_now) -> None:
        c = self.config
        self.s = min(self._s0 + c.scan_speed_m_s * (t - self._scan_t0), self._s_end)
        p, R, i = self._pose_at(self.s)
        if self._resume_pose is not None:  # blend from the break pose into the plan
            u = min((self.s - self._s0) / RESUME_BLEND_M, 1.0)
            w = u * u * (3.0 - 2.0 * u)  # smoothstep: no velocity step in the target at either end
            p = (1 - w) * self._resume_pose[:3, 3] + w * p
            R = _slerp_R(self._resume_pose[:3, :3], R, w)
            if u >= 1.0:
                self._resume_pose = None
        self._target = (p, R, c.scan_force_n)
        if self._new_us_frame(t):
            lag = c.sensor_latency_frames * c.ultrasound_every  # steps since the frame's exposure
            p_us, R_us = self._poses[0]  # lag steps back (or the first pose, before the deque fills)
            self._record_frame(obs, t - lag * self.dt, p_us, R_us)
            if c.confidence_correction and t - self._last_conf_t >= c.confidence_every_s:
                self._last_conf_t = t
                conf = confidence_map(obs["bmode"])
                ang = correction_angle(conf)
                if ang.valid and abs(np.degrees(ang.theta)) >= c.correction_threshold_deg:
                    theta = float(np.clip(ang.theta, -np.radians(c.max_correction_deg), np.radians(c.max_correction_deg)))
                    self._apply_correction(theta, i)
                    self.corrections += 1
                    self.log(t, "confidence_correction", theta_deg=float(np.degrees(ang.theta)), index=i)
        if self._new_camera_frame(t):
            arm, robot = self._arm_masks(obs, info)
            trigger = self._trigger_global if self._whole_mask_only else self.trigger
            check = trigger.update_masks(np.asarray(arm, bool), robot)
            self.dice_log.append((t, check.dice, check.dice_min_segment))
            if check.triggered:
                # The arm began to move up to (lag + consecutive) camera frames earlier: the
                # frames since then image a moving phantom. Drop them; the break point is
                # where the last good frame was taken.
                # A smooth move starts slowly and lowers C_d only gradually: detection came up to
                # 0.66 s after the move began (stitching sweep, fast preset), so frames go back a
                # margin further; the resumed sweep rescans them from the break point.
                onset = (t - (c.dice_lag_frames + self._trigger_config.consecutive) * c.camera_every * self.dt
                         - ONSET_MARGIN_S)
                self._revert_corrections_since(onset, t)
                while self.frames and self.frames[-1].sweep == self.sweep and self.frames[-1].time > onset:
                    self.frames.pop()
                    self.frame_s.pop()
                while self._unsegmented and self._unsegmented[-1][0] >= len(self.frames):
                    self._unsegmented.pop()
                same = bool(self.frames) and self.frames[-1].sweep == self.sweep
                self._break_s = self.frame_s[-1] if same else self._s0
                # the pose the last good frame was taken at: where the scan picks up again
                self._break_pose = self.frames[-1].T_base_probe.copy() if same else self._sweep_start.copy()
                self._stop_for_motion(t, check, p_now, R_now)
                return
        if self.s >= self._s_end - 1e-9:
            self.sweep_complete = True
            up = p - HOVER_M * 3 * R[:, 2]
            self._segment = Segment(p, R, up, R, t)
            self._enter(Phase.FINISH, t)

    def _stop_for_motion(self, t, check, p_now, R_now, **detail) -> None:
        """The Dice monitor fired: hold the probe where it is, without force, and stop
        (`_break_s` / `_break_pose` already say where the sweep picks up again)."""
        self.log(t, "motion_detected", dice=float(check.dice), s=self.s, break_s=self._break_s, **detail)
        self._target = (p_now.copy(), R_now.copy(), 0.0)
        self._enter(Phase.STOPPED, t)

    def _record_frame(self, obs, t, p_now, R_now) -> None:
        if self._last_frame_pos is not None and np.linalg.norm(p_now - self._last_frame_pos) < FRAME_STEP_M:
            return
        self._last_frame_pos = p_now.copy()
        img = obs["bmode"]  # the env's own copy: kept as it is
        if self.vessel_segmenter is not None:
            self._unsegmented.append((len(self.frames), img))
        self.frames.append(TrackedFrame(t, img[::FRAME_STRIDE, ::FRAME_STRIDE].copy(), None,
                                        make_transform(R_now, p_now), self.sweep, FRAME_STRIDE))
        self.frame_s.append(self.s)

    def finish_frames(self) -> None:
        """Give the tracked frames their vessel masks (the vessel segmenter on the kept
        full-resolution B-mode images, in batches). Nothing in the loop reads them: the
        volume and the stitching (Eq. 9) are made after the scan, as in the paper, so the
        network runs here and not at 24 frames per second inside the loop. Until then each
        tracked frame keeps its B-mode image (206 kB; the default episode's 779 frames:
        160 MB). Idempotent; stitched_poses calls it."""
        if not self._unsegmented:
            return
        index, images = zip(*self._unsegmented)
        seg = self.vessel_segmenter
        if hasattr(seg, "masks"):  # the shipped net: batched, logits only where kept
            masks = seg.masks(list(images), FRAME_STRIDE)
        else:
            masks = [np.asarray(seg(im), bool)[::FRAME_STRIDE, ::FRAME_STRIDE] for im in images]
        for i, m in zip(index, masks):
            self.frames[i] = self.frames[i]._replace(vessel=m)
        self._unsegmented.clear()

    def _reregister(self, obs, info, t) -> None:
        from russ_sim.registration import reregister

        try:
            after = self._cloud(obs, info)
        except ValueError as exc:
            self.log(t, "reregister_failed", reason=str(exc))
            self.resumed.append(False)
            return self._end_sweep(t, "no arm cloud after the move")
        est = reregister(after, self.T_base_ct, self.skin_template)
        T_mc = est.T_mc
        belief = None
        if self.config.motion_model == "parts" and len(after.points) < 100:
            self.log(t, "reregister_failed", failure="parts", reason=f"the after-move cloud has {len(after.points)} points; need 100")
            self.resumed.append(False)
            return self._end_sweep(t, "too small an arm cloud after the move")
        if self.config.oracle_transform:
            T_mc = self._true_T_base_ct(info) @ invert(self.T_base_ct)
        elif self.config.motion_model == "parts":
            res, belief = self._register_parts(after, est)
            failed, kind, reason = not res.success, "parts", res.reason
            fitness, rmse = float(res.fitness.min()), float(res.rmse.max())
            if belief is not None:
                T_mc = belief.T_upper @ invert(self.T_base_ct)
        else:
            failed, kind, reason = not est.result.success, est.result.failure, est.result.reason
            fitness, rmse = float(est.result.fitness), float(est.result.rmse)
        if self.config.oracle_transform:
            failed, fitness, rmse = False, float(est.result.fitness), float(est.result.rmse)
        found = est.result.failure != "no-hypothesis" and np.all(np.isfinite(T_mc))  # a pose at all, good or not
        candidate = belief if belief is not None else (self._rigid_belief(T_mc @ self.T_base_ct) if found else None)
        if candidate is not None:  # every estimate, taken or not: the metrics' TRE of what the pipeline saw
            self.reregistrations.append((float(t), candidate, not failed))
        if failed:
            if kind in RECAPTURE_FAILURES + ("parts",) and self._recaptures < MAX_RECAPTURES:
                self._recaptures += 1
                self.log(t, "reregister_retry", failure=kind, reason=reason, attempt=self._recaptures)
                self._depths = []  # average fresh frames of the still arm
                return
            self.log(t, "reregister_failed", failure=kind, reason=reason)
            self.resumed.append(False)
            return self._end_sweep(t, f"re-registration failed ({kind}: {reason})")
        self._pending_T_mc = T_mc
        self._pending_belief = candidate
        if self.config.oracle_transform:
            self._pending_quality = bool(est.result.success and est.result.rmse < 2e-3 and est.result.fitness > 0.9)
        elif belief is not None:  # each part landed (its fitness: the share of its whole template a camera sees)
            self._pending_quality = rmse < 2e-3
        else:
            self._pending_quality = bool(rmse < 2e-3 and fitness > 0.9)
        self._phase_t = t
        detail = {}
        if belief is not None:
            flexion, rotation = belief.angles_deg
            detail = {"flexion_deg": flexion, "rotation_deg": rotation}
        self.log(t, "reregistered", rmse_mm=1e3 * rmse, fitness=fitness, **detail)

    def _rigid_belief(self, T_base_ct: np.ndarray):
        from russ_sim.registration.parts import ArmPose

        return ArmPose.rigid(T_base_ct, self.elbow_station, self.elbow_centre, PATH_BLEND_M)

    def _register_parts(self, after, est):
        """The upper arm and the forearm registered each (registration/parts.py), from
        several starts: the whole arm's re-registration, each part's own (a bent arm
        matches no rigid template whole; the part that moved with the board does), and
        the last belief (a bend leaves the upper arm, and the board, where they were). The
        start whose parts land on more of the cloud wins."""
        from russ_sim.registration import reregister
        from russ_sim.registration.parts import ArmPose, PartsConfig, best_fit, register_parts

        joint = np.eye(4)
        joint[:3, 3] = self.elbow_centre
        starts = []
        for k, e in [(None, est)] + [(k, reregister(after, self.beliefs[-1].T_upper if k == UPPER_ARM
                                                     else self.beliefs[-1].T_fore, self._part_templates[k]))
                                     for k in (UPPER_ARM, FOREARM)]:
            if e.result.failure != "no-hypothesis" and np.all(np.isfinite(e.T_base_ct)):
                starts.append(e.T_base_ct)  # a template pose that fits the whole arm, or one part
        starts.append(self.beliefs[-1].T_upper)
        results = [register_parts(self.skin_template.points, self._template_parts, joint, after.points, init,
                                  viewpoint=after.viewpoint, template_normals=self.skin_template.normals,
                                  config=PartsConfig(blend=PATH_BLEND_M)) for init in starts]
        # the start whose parts land best, the least residual among near ties
        best = best_fit([(float(r.fitness.min()), float(r.rmse.max())) for r in results], results)
        belief = ArmPose(best.T[UPPER_ARM], best.T[FOREARM], self.elbow_station, self.elbow_centre, PATH_BLEND_M)
        return best, belief

    def _decide_resume(self, t, marker_after) -> None:
        """Eq. 7 with the marker before and after the move; resume when e_mc < threshold."""
        from russ_sim.registration import e_mc

        T_mc, self._pending_T_mc = self._pending_T_mc, None
        err = float("nan")
        if self.marker_before is not None and marker_after is not None:
            err = e_mc(self.marker_before, marker_after, T_mc)
        self.e_mc_list.append(err)
        self.T_mc_list.append(T_mc)
        if np.isfinite(err):
            resume = err < self.config.resume_threshold_m
            basis = "e_mc"
        else:
            # The marker is hidden (case 2: the robot in contact stands between it and the
            # camera). Ours: resume on the registration's own quality when allowed.
            resume = self.config.resume_without_marker and self._pending_quality
            basis = "registration (marker not seen)"
        self.resumed.append(bool(resume))
        self.log(t, "e_mc", e_mc_mm=1e3 * err, resume=bool(resume), basis=basis)
        if not resume:
            return self._end_sweep(t, "e_mc above the threshold" if np.isfinite(err) else "marker not seen")
        belief, self._pending_belief = self._pending_belief, None
        # the break pose, carried from where the arm was believed to be to where it is now
        resume_pose = belief.poses(self.beliefs[-1].rest_poses(self._break_pose))[0]
        p_break = self._break_pose[:3, 3]
        shift = float(np.linalg.norm(resume_pose[:3, 3] - p_break))
        turn = float(np.degrees(np.linalg.norm(mat_to_rotvec(resume_pose[:3, :3] @ self._break_pose[:3, :3].T))))
        if shift < FALSE_ALARM_M and turn < FALSE_ALARM_DEG:
            # no move found: the stop was a false alarm. The slice scores re-fire on the same
            # occlusion pattern (measured: 4 more false stops 10 mm apart in one case-2 episode),
            # so from here on only Eq. 6 on the whole mask — the paper's criterion — may stop the robot
            self._whole_mask_only = True
            self.log(t, "false_alarm", shift_mm=1e3 * shift, turn_deg=turn)
        self.T_base_ct = T_mc @ self.T_base_ct
        self.marker_before = marker_after
        # the whole path follows the phantom (rolls and arc lengths stay); resume at the break
        from russ_sim.planning import bend_trajectory, map_trajectory

        if self.config.motion_model == "parts":  # each pose with its part, bent over the elbow
            self.trajectory = bend_trajectory(self._plan_ct, belief)
        else:
            self.trajectory = map_trajectory(self.trajectory, T_mc, 0)
        self.beliefs.append(belief)
        self.belief_since.append(float(t))
        self.sweep += 1
        self.s = self._break_s
        self._last_frame_pos = None
        self._resume_pose = T_mc @ self._break_pose if self.config.motion_model == "rigid" else resume_pose
        self._trim_to_reach(t)
        if self._s_end - self.s < FRAME_STEP_M:
            return self._end_sweep(t, "break point out of the robot's reach after the move")
        p0, R0 = self._start_pose()
        hover = p0 - HOVER_M * R0[:, 2]
        # a bent arm as registered (the template placed where the belief puts it; the
        # camera's cloud may miss what rises out of its height filter); a rigid arm lies
        # flat on its board, and the straight move back clears it
        bent = not np.allclose(belief.relative, np.eye(4), atol=1e-9)
        arm = belief.points(self.skin_template.points) if bent else None
        self._segment = clear_of(arm, self._target[0], self._target[1], hover, R0, t, RETURN_CLEARANCE_M)
        if isinstance(self._segment, SegmentChain):
            self.log(t, "return_around_arm", height_mm=1e3 * float(self._segment.segments[1].p0[2]))
        self._reset_triggers()
        self._enter(Phase.RETURN, t, s=self.s)

    def _end_sweep(self, t, reason) -> None:
        self.failure = reason
        p, R = self._target[0], self._target[1]
        self._segment = Segment(p, R, *self._home, t)
        self._enter(Phase.FINISH, t, reason=reason)

    def _true_T_base_ct(self, info) -> np.ndarray:
        if info is None or "phantom_pose" not in info:
            raise ValueError("oracle_transform needs info['phantom_pose'] (ground truth) from the env")
        pp = info["phantom_pose"]
        return make_transform(quat_to_mat(pp[3:]), pp[:3])

    # --- stitching -----------------------------------------------------------------

    def stitched_poses(self, method: str) -> list[np.ndarray]:
        """Probe poses of every tracked frame placed for compounding after the last move:
        'none' (as recorded), 'registration' (earlier sweeps carried by T_mc) or 'fine'
        (Eq. 8–9 at each junction)."""
        from russ_sim.compounding import STITCH_METHODS

        if method not in STITCH_METHODS:
            raise ValueError(f"method must be one of {STITCH_METHODS}, got {method!r}")
        self.finish_frames()
        poses = [f.T_base_probe for f in self.frames]
        sweeps = np.array([f.sweep for f in self.frames])
        if method == "none" or not self.T_mc_list:
            return [T.copy() for T in poses]
        if self.config.motion_model == "parts":
            return self._stitched_parts(method, poses, sweeps)
        out = [T.copy() for T in poses]
        for k, T_mc in enumerate(self.T_mc_list[: self.sweep]):
            before = np.nonzero(sweeps <= k)[0]
            after = np.nonzero(sweeps == k + 1)[0]
            if len(before) == 0:
                continue
            moved = [out[i] for i in before]
            if method == "fine" and len(after) > 0:
                la, fi = before[-1], after[0]
                # the junction frames' own centroids, as in Eq. 9 (the vessel drifts across the
                # image along the path: a median over neighbours would compare other slices)
                c_be = self._centroid(self.frames[la])
                c_af = self._centroid(self.frames[fi])
                moved = fine_adjustment(moved, T_mc, out[la], out[fi], c_be, c_af)
            else:
                moved = registration_poses(moved, T_mc)
            for i, T in zip(before, moved):
                out[i] = T
        return out

    def _stitched_parts(self, method: str, poses: list[np.ndarray], sweeps: np.ndarray) -> list[np.ndarray]:
        """stitched_poses of the part-wise pipeline: sweep k's frames go from where the arm
        was believed to be then (beliefs[k]) back to the rest arm and on to the last belief,
        each with its part and bent over the elbow; 'fine' then closes each junction as
        Eq. 8–9 do, with the bend in place of T_mc."""
        last = self.beliefs[self.sweep]
        out = [T.copy() for T in poses]
        for k in range(self.sweep):
            idx = np.nonzero(sweeps == k)[0]
            if len(idx):
                moved = last.poses(self.beliefs[k].rest_poses(np.stack([poses[i] for i in idx])))
                for i, T in zip(idx, moved):
                    out[i] = T
        if method == "fine":
            for k in range(self.sweep):  # each junction, the earlier frames shifted onto the later sweep's start
                before = np.nonzero(sweeps <= k)[0]
                after = np.nonzero(sweeps == k + 1)[0]
                if not len(before) or not len(after):
                    continue
                la, fi = before[-1], after[0]
                moved = fine_adjustment([out[i] for i in before], np.eye(4), out[la], out[fi],
                                        self._centroid(self.frames[la]), self._centroid(self.frames[fi]))
                for i, T in zip(before, moved):
                    out[i] = T
        return out

    @staticmethod
    def _centroid(frame: TrackedFrame):
        if frame.vessel is None:
            return None
        return vessel_centroid_px(frame.vessel, frame.stride)
