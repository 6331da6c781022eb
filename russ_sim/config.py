"""Task configuration: one frozen dataclass, loaded from `envs/<task>.yaml`, overridable
field by field (`gym.make(id, **overrides)`), validated with messages that name the valid
choices. SI units inside; the field name carries the unit where it is not obvious."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path

import yaml

from russ_sim.paths import ENVS_DIR

ACTION_MODES = ("absolute", "delta")
MASK_BACKENDS = ("learned", "threshold", "oracle")
MOVE_CASES = (1, 2)  # paper Sec. IV: 1 = robot leaves the camera view, 2 = robot stays in contact


@dataclass(frozen=True)
class TaskConfig:
    """Everything a scan episode depends on (the env's and the policy's settings)."""

    name: str = "motion_aware_scan"
    # --- phantom moves (paper Sec. IV: within 110 × 140 mm and up to 80° about the vertical)
    moves: int = 1
    move_window_s: tuple[float, float] = (14.0, 30.0)  # sim-time window in which moves start
    move_duration_s: tuple[float, float] = (1.0, 2.0)  # each move is smooth (minimum jerk)
    move_translation_m: tuple[float, float] = (0.110, 0.140)  # rectangle (x, y) in {b}, centred on the start pose
    move_rotation_deg: float = 80.0  # |yaw| drawn uniformly up to this
    move_min_gap_s: float = 12.0  # between the starts of two moves (time to stop, register, resume)
    move_case: int = 1
    initial_jitter_m: float = 0.0  # uniform ± of the phantom's start position (x, y)
    initial_jitter_deg: float = 0.0
    start_parked: bool = True  # robot starts leaned back out of the camera's view (else at `home`)
    # --- rates (the real system: robot 100 Hz, US 50 fps, Kinect 30 fps)
    control_hz: float = 100.0  # one env step = one control period
    ultrasound_fps: float = 50.0  # rendered every round(control_hz / fps) steps
    camera_fps: float = 30.0  # ditto: 30 fps at 100 Hz → every 3 steps = 33.3 fps
    # --- sensors
    camera_width: int = 512
    camera_height: int = 384
    # Each sensor's frame is observed this many of its frame periods after its exposure (0 or
    # 1: camera 30 ms, ultrasound 20 ms; the full-resolution still one camera period).
    sensor_latency_frames: int = 0
    # At latency 1, render the sensors in a second process (russ_sim/sensors/server.py) while
    # the caller works on the frames before: the same frames as rendering the state in-process.
    sensor_process: bool = False
    depth_noise: bool = True
    observe_rgb: bool = True
    observe_depth: bool = True
    observe_bmode: bool = True
    # A full-resolution colour+depth still (Kinect 4:3 mode) every `still_every_s`, in
    # info["camera_still"]: the ArUco marker needs ~30 px, which 512×384 does not give,
    # and 1536×1152 is too big to copy into every step's observation. 0 disables it.
    still_width: int = 1536
    still_every_s: float = 1.0
    ground_truth_masks: bool = False  # info["arm_mask"/"robot_mask"] on camera frames (oracle ablation, labels)
    # --- action
    action_mode: str = "absolute"
    max_force_n: float = 20.0  # upper bound of the desired-force action
    delta_translation_m: float = 0.002  # delta mode: a full-scale action per step
    delta_rotation_rad: float = 0.02
    delta_force_n: float = 0.5
    # --- episode
    episode_s: float = 150.0  # truncation
    safety_force_n: float = 25.0  # contact force above this ends the episode (terminated)
    # --- reward (terms are in info["reward_terms"]; the reward is their weighted sum)
    target_force_n: float = 5.0
    reward_weights: dict = field(default_factory=lambda: {
        "visibility": 0.01, "progress": 10.0, "force": 0.01, "safety": 1.0})
    # --- policy (the paper's pipeline; switches for ablations)
    scan_speed_m_s: float = 0.012
    sweep_start_m: float = 0.0  # scan from this arc length of the planned path …
    sweep_length_m: float = 0.0  # … for this long (0: to the end of the path)
    scan_force_n: float = 5.0
    confidence_correction: bool = True
    confidence_every_s: float = 0.5  # confidence map / Eq. 4 rate while scanning
    correction_threshold_deg: float = 3.0  # |θ_c| below this is left alone
    plan_tilt_error_deg: float = 0.0  # experiment knob: every planned pose tilted in-plane by this (a wrong normal)
    n_update: int = 5  # N_up, poses Eq. 5 spreads a correction over
    max_correction_deg: float = 10.0  # one θ_c is clipped to this (ours: the paper shows ~10°)
    max_roll_deg: float = 15.0  # the accumulated in-plane correction of any pose stays within this
    dice_threshold: float = 0.95  # T_dice, Eq. 6
    dice_lag_frames: int = 6  # j in Eq. 6 (camera frames; 0.18 s at 33 fps)
    registration_frames: int = 5  # depth frames of the still scene averaged into P_c (registration.average_depth)
    resume_threshold_m: float = 0.01  # e_mc < 1 cm → resume (Eq. 7)
    resume_without_marker: bool = True  # marker hidden: resume if the registration is good (ours)
    mask_backend: str = "learned"  # arm mask: "learned" (UNet-VGG16), "threshold" (colour/depth baseline), "oracle" (GT)
    oracle_transform: bool = False  # ablation: true T_mc instead of registration
    fine_adjustment: bool = True  # Eq. 8–9 when stitching

    def __post_init__(self) -> None:
        def positive(*names):
            for n in names:
                v = getattr(self, n)
                if not (isinstance(v, (int, float)) and v > 0):
                    raise ValueError(f"{n} must be > 0, got {v!r}")

        def interval(name, lo_min=0.0):
            v = getattr(self, name)
            if not (isinstance(v, (tuple, list)) and len(v) == 2 and lo_min <= v[0] <= v[1]):
                raise ValueError(f"{name} must be a pair (low, high) with {lo_min} <= low <= high, got {v!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))

        if not (isinstance(self.moves, int) and self.moves >= 0):
            raise ValueError(f"moves must be an integer >= 0, got {self.moves!r}")
        for n in ("move_window_s", "move_duration_s", "move_translation_m"):
            interval(n)
        if self.move_duration_s[0] <= 0:
            raise ValueError(f"move_duration_s must be > 0, got {self.move_duration_s}")
        if not 0 <= self.move_rotation_deg <= 180:
            raise ValueError(f"move_rotation_deg must be in [0, 180], got {self.move_rotation_deg}")
        if self.move_case not in MOVE_CASES:
            raise ValueError(f"move_case must be one of {MOVE_CASES} (1: robot out of view, 2: in contact), got {self.move_case!r}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.sweep_start_m < 0 or self.sweep_length_m < 0:
            raise ValueError(f"sweep_start_m and sweep_length_m must be >= 0, got {self.sweep_start_m}, {self.sweep_length_m}")
        positive("control_hz", "ultrasound_fps", "camera_fps", "max_force_n", "delta_translation_m",
                 "delta_rotation_rad", "delta_force_n", "episode_s", "safety_force_n", "scan_speed_m_s",
                 "confidence_every_s", "resume_threshold_m", "move_min_gap_s")
        for n in ("ultrasound_fps", "camera_fps"):
            if getattr(self, n) > self.control_hz:
                raise ValueError(f"{n} ({getattr(self, n)}) cannot exceed control_hz ({self.control_hz})")
        if not (isinstance(self.camera_width, int) and isinstance(self.camera_height, int)):
            raise ValueError("camera_width and camera_height must be integers")
        if not (isinstance(self.still_width, int) and self.still_width % 4 == 0 and 0 < self.still_width <= 2048):
            raise ValueError(f"still_width must be a multiple of 4 in (0, 2048] (4:3 still), got {self.still_width!r}")
        if self.sensor_latency_frames not in (0, 1):
            raise ValueError(f"sensor_latency_frames must be 0 or 1, got {self.sensor_latency_frames!r}")
        if self.sensor_process and self.sensor_latency_frames != 1:
            raise ValueError("sensor_process needs sensor_latency_frames=1 (a frame arrives a period after exposure)")
        if self.still_every_s < 0:
            raise ValueError(f"still_every_s must be >= 0 (0 = no stills), got {self.still_every_s}")
        if self.mask_backend not in MASK_BACKENDS:
            raise ValueError(f"mask_backend must be one of {MASK_BACKENDS}, got {self.mask_backend!r}")
        if self.mask_backend == "oracle" and not self.ground_truth_masks:
            object.__setattr__(self, "ground_truth_masks", True)  # the oracle reads them
        if not 0 <= self.scan_force_n <= self.max_force_n:
            raise ValueError(f"scan_force_n must be in [0, max_force_n={self.max_force_n}], got {self.scan_force_n}")
        if not 0 < self.dice_threshold < 1:
            raise ValueError(f"dice_threshold must be in (0, 1), got {self.dice_threshold}")
        if not (isinstance(self.dice_lag_frames, int) and self.dice_lag_frames >= 1):
            raise ValueError(f"dice_lag_frames must be an integer >= 1, got {self.dice_lag_frames!r}")
        if not (isinstance(self.registration_frames, int) and self.registration_frames >= 1):
            raise ValueError(f"registration_frames must be an integer >= 1, got {self.registration_frames!r}")
        if not (isinstance(self.n_update, int) and self.n_update >= 1):
            raise ValueError(f"n_update must be an integer >= 1, got {self.n_update!r}")
        unknown = set(self.reward_weights) - {"visibility", "progress", "force", "safety"}
        if unknown:
            raise ValueError(f"unknown reward_weights {sorted(unknown)}; valid: visibility, progress, force, safety")

    @property
    def ultrasound_every(self) -> int:
        return max(1, round(self.control_hz / self.ultrasound_fps))

    @property
    def camera_every(self) -> int:
        return max(1, round(self.control_hz / self.camera_fps))

    @property
    def still_every(self) -> int:
        """Steps between full-resolution stills (0: none)."""
        return 0 if self.still_every_s == 0 else max(1, round(self.still_every_s * self.control_hz))


FIELD_NAMES = tuple(f.name for f in fields(TaskConfig))


def tasks_dir() -> Path:
    return ENVS_DIR


def available_tasks() -> list[str]:
    return sorted(p.stem for p in tasks_dir().glob("*.yaml"))


def load_task(task: str = "motion_aware_scan", **overrides) -> TaskConfig:
    """`envs/<task>.yaml` with `overrides` on top; unknown keys are refused by name."""
    path = tasks_dir() / f"{task}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown task {task!r}; available: {available_tasks()}")
    with open(path) as f:
        values = yaml.safe_load(f) or {}
    if not isinstance(values, dict):
        raise ValueError(f"{path} must hold a mapping of TaskConfig fields")
    for source, keys in ((str(path), values), ("overrides", overrides)):
        unknown = sorted(set(keys) - set(FIELD_NAMES))
        if unknown:
            raise ValueError(f"unknown config keys {unknown} in {source}; valid keys: {', '.join(FIELD_NAMES)}")
    values.update(overrides)
    for k, v in values.items():  # YAML lists → tuples for the pair fields
        if isinstance(v, list):
            values[k] = tuple(v)
    return TaskConfig(**values)


def replace(config: TaskConfig, **changes) -> TaskConfig:
    unknown = sorted(set(changes) - set(FIELD_NAMES))
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; valid keys: {', '.join(FIELD_NAMES)}")
    return dataclasses.replace(config, **changes)
