"""Task configuration: one frozen dataclass, loaded from `envs/<task>.yaml` (or any task
file), overridable field by field (`gym.make(id, **overrides)`, `russ-sim run --set`).

Every value, whichever route it comes by, passes one validation layer (`validate`): its
type from the dataclass annotation (a bool field takes only a bool, an int field no
fraction, a float field a finite number, never a string), then the field's range in
`RULES`. Errors are `ConfigError` (a ValueError) naming the field, the value given and what
is valid. SI units inside; the field name carries the unit where it is not obvious."""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from russ_sim.paths import ENVS_DIR

ACTION_MODES = ("absolute", "delta")
MASK_BACKENDS = ("learned", "threshold", "oracle")
# Dice trigger (Eq. 6): "segments" = per slice along the arm with averaged masks (ours),
# "global" = the paper's rule, one Dice of the whole mask of single frames
TRIGGER_MODES = ("segments", "global")
MOVE_CASES = (1, 2)  # paper Sec. IV: 1 = robot leaves the camera view, 2 = robot stays in contact
# What a move does: the paper's rigid move of the phantom with its board; elbow flexion or
# forearm rotation, the board still; or all three (russ_sim/envs/moves.py)
MOVE_KINDS = ("rigid", "flexion", "rotation", "combined")
# How the pipeline models the arm after a move: one rigid body (the paper's), or the upper
# arm and the forearm each rigid, joined at the elbow (russ_sim/registration/parts.py)
MOTION_MODELS = ("rigid", "parts")
REWARD_TERMS = ("visibility", "progress", "force", "safety")
# The highest force applied in robotic ultrasound exams found by the systematic review
# Sensors 25(11):3415, 2025 (26 studies, abdominal exams): no task may allow more contact force.
SAFETY_FORCE_LIMIT_N = 34.5
# At 0.1 m/s consecutive B-mode frames at 50 fps lie 2 mm apart, four voxels of the 0.5 mm
# compounding grid: faster leaves gaps in the volume. The default scan is 12 mm/s.
MAX_SCAN_SPEED_M_S = 0.1
ERROR_PROFILES = ("ideal", "realistic")  # russ_sim/sensors/errors.py holds each profile's values
DEPTH_BIAS_LIMIT_MM = 11.0  # the Azure Kinect spec's bound on its systematic error (plus 0.1 % of the distance)
CAMERA_MAX_SIZE = (2048, 1536)  # the Kinect colour mode (russ_sim.sensors.camera.MAX_SIZE)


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
    move_kind: str = "rigid"
    move_flexion_deg: tuple[float, float] = (10.0, 30.0)  # elbow flexion after a move, uniform in this range
    move_forearm_rotation_deg: tuple[float, float] = (10.0, 30.0)  # |pronation or supination| after a move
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
    # --- error model (russ_sim/sensors/errors.py): "ideal" or "realistic" sets every source;
    # a source's own setting (None: the profile's) overrides it
    error_profile: str = "ideal"
    depth_bias_mm: float | None = None  # systematic depth error, mm RMS at 1 m
    device_seed: int = 0  # which devices: the Kinect's systematic depth field, the probe calibration's error
    probe_calibration_mm: float | None = None  # error of the probe (tool) calibration the robot reports poses with, mm
    depth_incidence: bool | None = None  # depth noise grows as 1 / cos(incidence angle)
    depth_flying_pixels: float | None = None  # share of depth-edge pixels kept at a mixed depth (flying pixels)
    depth_multipath_mm: float | None = None  # extra depth read at concave junctions (multipath), mm
    rgb_extrinsic_deg: float | None = None  # RMS rotation error per axis of the colour-to-depth extrinsic, deg
    rgb_exposure_ms: float | None = None  # colour exposure, ms: a moving phantom is blurred over it (0: instantaneous)
    joint_offset_deg: float | None = None  # RMS zero-offset error of the robot's joint encoders, deg
    link_length_mm: float | None = None  # RMS error of the robot model's link frame offsets, mm per component
    torque_offset_nm: float | None = None  # RMS offset of each joint torque sensor, N·m
    torque_noise_nm: float | None = None  # white noise of each joint torque sensor read, N·m (std)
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
    safety_force_n: float = 25.0  # contact force above this ends the episode (at most SAFETY_FORCE_LIMIT_N)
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
    dice_slice_threshold: float | None = 0.98  # the trigger's slice score threshold (None: T_dice)
    dice_lag_frames: int = 6  # j in Eq. 6 (camera frames; 0.18 s at 33 fps)
    trigger_mode: str = "segments"  # Eq. 6 per slice of the arm ("segments") or on the whole mask ("global", the paper)
    registration_frames: int = 5  # depth frames of the still scene averaged into P_c (registration.average_depth)
    resume_threshold_m: float = 0.01  # e_mc < 1 cm → resume (Eq. 7)
    motion_model: str = "rigid"
    resume_without_marker: bool = True  # marker hidden: resume if the registration is good (ours)
    mask_backend: str = "learned"  # arm mask: "learned" (UNet-VGG16), "threshold" (colour/depth baseline), "oracle" (GT)
    oracle_transform: bool = False  # ablation: true T_mc instead of registration
    fine_adjustment: bool = True  # Eq. 8–9 when stitching

    def __post_init__(self) -> None:
        validate(self)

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
FIELD_TYPES: dict[str, Any] = typing.get_type_hints(TaskConfig)


class ConfigError(ValueError):
    """A task setting or task file that is not valid. The message names the field (or the
    file and line), the value given and what is valid; `field` is the field's name if one."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def _not_bool(v: Any) -> bool:
    return not isinstance(v, (bool, np.bool_))


def _typed(name: str, tp: Any, v: Any) -> Any:
    """`v` as a value of the annotation `tp` (ints and floats as Python numbers, lists of a
    pair as tuples), or a ConfigError naming the field."""
    def wrong(what: str) -> ConfigError:
        return ConfigError(f"{name}={v!r} is not valid: must be {what}, got a {type(v).__name__}", name.split("[")[0])

    args = typing.get_args(tp)
    if type(None) in args and len(args) == 2:  # X | None: None (use the profile's value) or an X
        return None if v is None else _typed(name, next(a for a in args if a is not type(None)), v)
    if tp is bool:
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        raise wrong("true or false (a bool)")
    if tp is int:
        if isinstance(v, numbers.Integral) and _not_bool(v):
            return int(v)
        if isinstance(v, numbers.Real) and _not_bool(v) and math.isfinite(v) and float(v).is_integer():
            return int(v)
        raise wrong("an integer")
    if tp is float:
        if isinstance(v, numbers.Real) and _not_bool(v):
            if math.isfinite(v):
                return float(v)
            raise ConfigError(f"{name}={v!r} is not valid: must be a finite number", name.split("[")[0])
        raise wrong("a number")
    if tp is str:
        if isinstance(v, str):
            return v
        raise wrong("a string")
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if isinstance(v, (tuple, list)) and len(v) == len(args):
            return tuple(_typed(f"{name}[{k}]", a, x) for k, (a, x) in enumerate(zip(args, v)))
        raise wrong(f"a list of {len(args)} values")
    if tp is dict or typing.get_origin(tp) is dict:
        if isinstance(v, Mapping):
            return dict(v)
        raise wrong("a mapping")
    raise TypeError(f"TaskConfig.{name}: its annotation {tp!r} has no type check in russ_sim.config._typed")


@dataclass(frozen=True)
class Rule:
    """What a field's value must satisfy once its type is right: `ok(value, config)`, and
    `valid(config)` says it in words for the error message."""

    ok: Callable[[Any, TaskConfig], bool]
    valid: Callable[[TaskConfig], str]


def _bound(c: TaskConfig, b: float | str | None) -> float | None:
    return getattr(c, b) if isinstance(b, str) else b


def _show(c: TaskConfig, b: float | str) -> str:
    return f"{b}={getattr(c, b):g}" if isinstance(b, str) else f"{b:g}"


def _within(v: float, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> bool:
    return ((lo is None or (v > lo if lo_open else v >= lo))
            and (hi is None or (v < hi if hi_open else v <= hi)))


def _interval(c: TaskConfig, lo, hi, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_show(c, lo)}, {_show(c, hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_show(c, lo)}"
    return f"{'<' if hi_open else '<='} {_show(c, hi)}"


def _words(text: str, unit: str, why: str) -> str:
    return text + (f" {unit}" if unit else "") + (f" ({why})" if why else "")


def number(lo: float | str | None = None, hi: float | str | None = None, *, lo_open: bool = False,
           hi_open: bool = False, unit: str = "", why: str = "") -> Rule:
    """A number in an interval; a bound given as a field name is that field's value."""
    return Rule(lambda v, c: _within(v, _bound(c, lo), _bound(c, hi), lo_open, hi_open),
                lambda c: _words(_interval(c, lo, hi, lo_open, hi_open), unit, why))


def source_setting(hi: float, unit: str, what: str = "a number") -> Rule:
    """An error source's setting: null (the profile's value) or `what` in [0, hi] `unit`."""
    return Rule(lambda v, c: v is None or 0 <= v <= hi,
                lambda c: f"null (the profile's value) or {what} in [0, {hi:g}]{' ' + unit if unit else ''}")


def one_of(choices: tuple, why: str = "") -> Rule:
    return Rule(lambda v, c: v in choices, lambda c: _words(f"one of {choices}", "", why))


def flag() -> Rule:
    """A bool: its type check is all there is to it."""
    return Rule(lambda v, c: True, lambda c: "true or false")


def pair(lo: float, hi: float, *, first_open: bool = False, ordered: bool = True, unit: str = "",
         why: str = "") -> Rule:
    """Two numbers, each in [lo, hi] (the first > lo if `first_open`), low <= high if `ordered`."""
    def ok(v, c):
        return (_within(v[0], lo, hi, first_open, False) and _within(v[1], lo, hi, False, False)
                and (not ordered or v[0] <= v[1]))

    what = (f"a pair (low, high) with {lo:g} {'<' if first_open else '<='} low <= high <= {hi:g}" if ordered
            else f"a pair (x, y), each in [{lo:g}, {hi:g}]")
    return Rule(ok, lambda c: _words(what, unit, why))


def _weights_ok(v: dict, c: TaskConfig) -> bool:
    return all(k in REWARD_TERMS for k in v) and all(
        isinstance(w, numbers.Real) and _not_bool(w) and math.isfinite(w) and w >= 0 for w in v.values())


def _aspect_ok(v: int, c: TaskConfig) -> bool:  # the camera's own rule (CameraConfig), checked before any model
    return abs(c.camera_width / v - 4 / 3) <= 0.02


RULES: dict[str, Rule] = {
    "name": Rule(lambda v, c: re.fullmatch(r"[A-Za-z0-9_.-]+", v) is not None,
                 lambda c: "a non-empty name of letters, digits, '_', '-' or '.' (runs are filed under it)"),
    "moves": number(0, 100),
    "move_window_s": pair(0.0, math.inf, unit="s"),
    "move_duration_s": pair(0.0, math.inf, first_open=True, unit="s"),
    "move_translation_m": pair(0.0, 0.3, ordered=False, unit="m",
                               why="the phantom stays on the table: its mount is 0.38 m from the table's edge"),
    "move_rotation_deg": number(0, 180, unit="deg"),
    "move_min_gap_s": number(0, lo_open=True, unit="s"),
    "move_case": one_of(MOVE_CASES, "1: robot out of view, 2: in contact"),
    "move_kind": one_of(MOVE_KINDS, "rigid: the board moves; flexion / rotation: the elbow bends or the forearm "
                        "turns, the board still; combined: all three"),
    "move_flexion_deg": pair(0.0, 40.0, unit="deg", why="the elbow's range is 0-150 deg (AAOS 1965); the twin's "
                             "skin blend stays fold-free to 40"),
    "move_forearm_rotation_deg": pair(0.0, 80.0, unit="deg", why="80 deg of pronation and of supination (AAOS 1965)"),
    "initial_jitter_m": number(0, 0.1, unit="m", why="a placement jitter, below the paper's 110 x 140 mm moves"),
    "initial_jitter_deg": number(0, 180, unit="deg"),
    "start_parked": flag(),
    "control_hz": number(100, 1000, unit="Hz", why="the robot is commanded at >= 100 Hz; physics runs at 1 kHz"),
    "ultrasound_fps": number(0, "control_hz", lo_open=True, unit="Hz"),
    "camera_fps": number(0, "control_hz", lo_open=True, unit="Hz"),
    "camera_width": number(1, CAMERA_MAX_SIZE[0], unit="px", why="the Kinect colour mode"),
    "camera_height": Rule(lambda v, c: 1 <= v <= CAMERA_MAX_SIZE[1] and _aspect_ok(v, c),
                          lambda c: f"in [1, {CAMERA_MAX_SIZE[1]}] px with camera_width={c.camera_width} in 4:3 "
                                    f"(the Kinect's {CAMERA_MAX_SIZE[0]}x{CAMERA_MAX_SIZE[1]} mode)"),
    "sensor_latency_frames": one_of((0, 1)),
    "sensor_process": Rule(lambda v, c: not v or c.sensor_latency_frames == 1,
                           lambda c: "false unless sensor_latency_frames=1 (a frame arrives a period after exposure)"),
    "depth_noise": flag(),
    "error_profile": one_of(ERROR_PROFILES, "ideal: no sensor errors beyond the random noise; realistic: sourced "
                                            "device errors (docs/errors.md)"),
    "depth_bias_mm": Rule(lambda v, c: v is None or 0 <= v <= DEPTH_BIAS_LIMIT_MM,
                          lambda c: f"null (the profile's value) or a number in [0, {DEPTH_BIAS_LIMIT_MM:g}] mm (the "
                                    "Azure Kinect's systematic error bound, < 11 mm + 0.1 % of the distance)"),
    "device_seed": number(0),
    "probe_calibration_mm": source_setting(10, "mm"),
    "depth_incidence": Rule(lambda v, c: True, lambda c: "null (the profile's value), true or false"),
    "depth_flying_pixels": source_setting(1, "", "a share"),
    "depth_multipath_mm": source_setting(20, "mm"),
    "joint_offset_deg": source_setting(2, "deg"),
    "rgb_extrinsic_deg": source_setting(2, "deg"),
    "rgb_exposure_ms": Rule(lambda v, c: v is None or 0 <= v <= 1000.0 / c.camera_fps,
                            lambda c: f"null (the profile's value) or a number in [0, {1000.0 / c.camera_fps:.2f}] ms "
                                      "(the exposure cannot exceed the frame period)"),
    "link_length_mm": source_setting(5, "mm"),
    "torque_offset_nm": source_setting(5, "N·m"),
    "torque_noise_nm": source_setting(5, "N·m"),
    "observe_rgb": flag(),
    "observe_depth": flag(),
    "observe_bmode": flag(),
    "still_width": Rule(lambda v, c: v % 4 == 0 and 0 < v <= CAMERA_MAX_SIZE[0],
                        lambda c: f"a multiple of 4 in (0, {CAMERA_MAX_SIZE[0]}] px (a 4:3 still)"),
    "still_every_s": number(0, unit="s", why="0 = no stills"),
    "ground_truth_masks": flag(),
    "action_mode": one_of(ACTION_MODES),
    "max_force_n": number(0, "safety_force_n", lo_open=True, unit="N",
                          why="the desired-force action stays within the safety limit"),
    "delta_translation_m": number(0, 0.01, lo_open=True, unit="m",
                                  why="per control step: 1 m/s at 100 Hz"),
    "delta_rotation_rad": number(0, math.pi, lo_open=True, unit="rad"),
    "delta_force_n": number(0, "max_force_n", lo_open=True, unit="N"),
    "episode_s": number(0, lo_open=True, unit="s"),
    "safety_force_n": number(0, SAFETY_FORCE_LIMIT_N, lo_open=True, unit="N",
                             why="the highest force of robotic exams, Sensors 25(11):3415, 2025"),
    "target_force_n": number(0, lo_open=True, unit="N"),
    "reward_weights": Rule(_weights_ok, lambda c: f"a mapping of {', '.join(REWARD_TERMS)} to finite numbers >= 0"),
    "scan_speed_m_s": number(0, MAX_SCAN_SPEED_M_S, lo_open=True, unit="m/s",
                             why="2 mm between B-mode frames at 50 fps"),
    "sweep_start_m": number(0, unit="m"),
    "sweep_length_m": number(0, unit="m", why="0 = to the end of the path"),
    "scan_force_n": number(0, "max_force_n", unit="N"),
    "confidence_correction": flag(),
    "confidence_every_s": number(0, lo_open=True, unit="s"),
    "correction_threshold_deg": number(0, 90, unit="deg"),
    "plan_tilt_error_deg": number(-90, 90, unit="deg"),
    "n_update": number(1),
    "max_correction_deg": number(0, 90, lo_open=True, unit="deg"),
    "max_roll_deg": number(0, 90, lo_open=True, unit="deg"),
    "dice_threshold": number(0, 1, lo_open=True, hi_open=True),
    "dice_slice_threshold": Rule(lambda v, c: v is None or 0 < v < 1,
                                 lambda c: "null (T_dice) or a number in (0, 1)"),
    "dice_lag_frames": number(1, unit="camera frames"),
    "trigger_mode": one_of(TRIGGER_MODES, "segments: Eq. 6 per slice, masks averaged; global: the paper's whole-mask Eq. 6"),
    "registration_frames": number(1, unit="depth frames"),
    "resume_threshold_m": number(0, lo_open=True, unit="m"),
    "motion_model": one_of(MOTION_MODELS, "rigid: the whole arm registered as one body (the paper's); parts: the "
                           "upper arm and the forearm each registered, the path bent over the elbow"),
    "resume_without_marker": flag(),
    "mask_backend": one_of(MASK_BACKENDS),
    "oracle_transform": flag(),
    "fine_adjustment": flag(),
}


def validate(config: TaskConfig) -> None:
    """Check every field of `config` (types from the annotations, then `RULES`), storing the
    values as their annotated types; ConfigError names the first bad field."""
    for name in FIELD_NAMES:
        object.__setattr__(config, name, _typed(name, FIELD_TYPES[name], getattr(config, name)))
    for name in FIELD_NAMES:
        rule = RULES.get(name)
        value = getattr(config, name)
        if rule is not None and not rule.ok(value, config):
            raise ConfigError(f"{name}={value!r} is not valid: must be {rule.valid(config)}", name)
    if config.mask_backend == "oracle" and not config.ground_truth_masks:
        object.__setattr__(config, "ground_truth_masks", True)  # the oracle reads them


def _unknown_keys(keys, where: str) -> None:
    unknown = sorted(str(k) for k in keys if k not in FIELD_NAMES)
    if unknown:
        raise ConfigError(f"unknown config keys {unknown}{where}; valid keys: {', '.join(FIELD_NAMES)}")


def _from_yaml(name: str, v: Any) -> Any:
    """YAML 1.1 reads `1e9` (no dot) as a string: a numeric field takes a string float() reads.
    Anything else is left for the type check to judge."""
    tp = FIELD_TYPES[name]
    if typing.get_origin(tp) is tuple and isinstance(v, (list, tuple)):
        return [_str_number(x) for x in v]
    return _str_number(v) if tp in (int, float) else v


def _str_number(v: Any) -> Any:
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def parse_setting(item: str) -> tuple[str, Any]:
    """One `KEY=VALUE` (`russ-sim run --set`): the value read as YAML, numbers YAML leaves as
    strings read as numbers; the key must be a TaskConfig field."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"a setting is KEY=VALUE, got {item!r}")
    _unknown_keys([key], "")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{key}: {text!r} is not a YAML value ({getattr(exc, 'problem', None) or exc})", key) from None
    return key, _from_yaml(key, value)


def tasks_dir() -> Path:
    return ENVS_DIR


def available_tasks() -> list[str]:
    return sorted(p.stem for p in tasks_dir().glob("*.yaml"))


def task_path(task: str | Path) -> Path:
    """A task's file: a Path, a string ending in .yaml/.yml or holding a '/', else the name
    of a task in envs/."""
    if isinstance(task, Path) or (isinstance(task, str) and (task.endswith((".yaml", ".yml")) or "/" in task)):
        path = Path(task)
        if not path.is_file():
            raise ConfigError(f"task file {path} does not exist (or is not a file)")
        return path
    if not isinstance(task, str):
        raise ConfigError(f"task must be a task name or a path to a .yaml file, got a {type(task).__name__}")
    path = tasks_dir() / f"{task}.yaml"
    if not path.is_file():
        raise ConfigError(f"unknown task {task!r}; available: {available_tasks()} (or give a path to a .yaml file)")
    return path


def read_task_file(path: Path) -> dict:
    """The settings a task file holds, by field. The file must be a non-empty YAML mapping of
    TaskConfig fields; its `name:` (the file's stem if absent) must be the file's stem, since
    runs and reports are filed under the name and `--task NAME` finds the file by it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"task file {path} cannot be read: {exc}") from None
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"task file {path}: YAML syntax error{where}: "
                          f"{getattr(exc, 'problem', None) or exc}") from None
    if values is None or values == {}:
        raise ConfigError(f"task file {path} is empty: it must hold TaskConfig fields, one `key: value` a line "
                          f"(at least `name: {path.stem}`)")
    if not isinstance(values, dict):
        raise ConfigError(f"task file {path} must hold a mapping of TaskConfig fields (`key: value` lines), "
                          f"got a {type(values).__name__}")
    _unknown_keys(values, f" in {path}")
    name = values.setdefault("name", path.stem)
    if name != path.stem:
        raise ConfigError(f"task file {path} says name: {name!r}, but its file stem is {path.stem!r}; a task's name "
                          f"is its file's stem: rename the file or the name so they match", "name")
    return {k: _from_yaml(k, v) for k, v in values.items()}


def load_task(task: str | Path = "motion_aware_scan", **overrides) -> TaskConfig:
    """The task file (`envs/<task>.yaml`, or a path) with `overrides` on top, validated;
    unknown keys are refused by name, a bad value from the file is reported with its path."""
    path = task_path(task)
    values = read_task_file(path)
    from_file = set(values) - set(overrides)
    _unknown_keys(overrides, " in the overrides")
    values.update(overrides)
    try:
        return TaskConfig(**values)
    except ConfigError as exc:
        if exc.field in from_file:
            raise ConfigError(f"{path}: {exc}", exc.field) from None
        raise


def replace(config: TaskConfig, **changes) -> TaskConfig:
    """`config` with `changes`, validated like a new one."""
    _unknown_keys(changes, "")
    return dataclasses.replace(config, **changes)
