"""Held-out evaluation of the perception nets (the paper's Table I and more).

  * `evaluate_segmentation`: fresh domain-randomised renders from seeds never used in
    training, through the public callables (`load_arm_segmenter`), Dice at the camera's
    resolution, milliseconds per image (resize + net + resize back + threshold), for
    each backend; and the forward time of the full-width (paper-size) UNet-VGG16.
  * `evaluate_vessel`: held-out B-mode sweeps (other positions, scatterer seeds and
    dynamic ranges) → vessel centroid error in mm.
  * `trigger_scenarios`: the motion trigger on the default scene, the robot's probe
    sweeping back and forth along the arm in contact (kinematic, by IK), camera noise
    on: a static phantom for `static_s` seconds must not trigger; 5 mm translations
    (across and along the arm, both signs) and ±3° rotations must trigger soon.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import mujoco
import numpy as np
import torch

from russ_sim.perception.dice import dice
from russ_sim.perception.motion import MotionTrigger, MotionTriggerConfig
from russ_sim.perception.unet_vgg16 import UNetVGG16, count_parameters, fuse_for_inference


def _occluded(arm: np.ndarray, robot: np.ndarray, margin: int = 3) -> bool:
    """The robot touches or covers the arm's outline (dilated by `margin` px)."""
    import cv2

    k = 2 * margin + 1
    near = cv2.dilate(arm.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    return bool(np.count_nonzero(near & robot) > 0)


def evaluate_segmentation(variant: str, n_images: int, seed: int, backends: tuple[str, ...] = ("learned", "threshold"),
                          weights: str | None = None, progress: bool = True, randomize_look: bool = True,
                          precision: str = "auto") -> dict:
    """Dice mean/std and ms per image for each backend on `n_images` fresh renders
    (randomize_look False: the default scene's look, only phantom and robot poses drawn;
    precision: the learned net's, see perception.precision)."""
    from tqdm import tqdm

    from russ_sim.perception.segmenter import load_arm_segmenter
    from russ_sim.training.arm_scenes import ArmSceneConfig, ArmSceneRenderer

    renderer = ArmSceneRenderer(ArmSceneConfig(variant=variant, randomize_look=randomize_look))
    rng = np.random.default_rng(seed)
    segs = {b: load_arm_segmenter(variant, b, weights=weights if b == "learned" else None, precision=precision)
            for b in backends}
    scores = {b: [] for b in backends}
    times = {b: [] for b in backends}
    occluded = []
    try:
        for _ in tqdm(range(n_images), desc=f"eval {variant} (seed {seed})", disable=not progress, unit="img"):
            f = renderer.sample(rng)
            occluded.append(_occluded(f.arm, f.robot))
            for b, seg in segs.items():
                t0 = time.perf_counter()
                mask = seg(f.rgb)
                times[b].append(1e3 * (time.perf_counter() - t0))
                scores[b].append(dice(mask, f.arm))
    finally:
        renderer.close()
    occ = np.asarray(occluded)
    out = {"variant": variant, "randomized": randomize_look, "n_images": n_images, "seed": seed,
           "n_occluded": int(occ.sum()),
           "frame_size": [renderer.config.width, renderer.config.height], "backends": {}}
    for b in backends:
        s = np.asarray(scores[b])
        t = np.asarray(times[b][min(3, len(times[b]) - 1):])  # first calls warm up the allocator
        row = {"dice_mean": float(s.mean()), "dice_std": float(s.std()), "dice_min": float(s.min()),
               "dice_occluded_mean": float(s[occ].mean()) if occ.any() else float("nan"),
               "ms_median": float(np.median(t)), "ms_mean": float(t.mean()), "ms_std": float(t.std()),
               "dice": s.tolist(), "occluded": occ.tolist()}
        if b == "learned":
            row["input_size"] = list(segs[b].input_size)
            row["width"] = float(segs[b].train_config.get("width", float("nan")))
            row["weights"] = str(segs[b].path)
        out["backends"][b] = row
    return out


def time_full_width(input_size: tuple[int, int], repeats: int = 5, width: float = 1.0) -> dict:
    """Forward time (ms, median) of the UNet-VGG16 at `width` (1.0: the paper's size), fused
    for inference like the shipped one. Random weights: only the time is measured."""
    model = fuse_for_inference(UNetVGG16(width=width, n_classes=2))
    x = torch.rand(1, 3, input_size[1], input_size[0]).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        model(x)
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            t.append(1e3 * (time.perf_counter() - t0))
    return {"width": width, "input_size": list(input_size), "parameters": count_parameters(model),
            "ms_median": float(np.median(t))}


def evaluate_vessel(n_sweeps: int = 12, frames_per_sweep: int = 25, seed: int = 12, weights: str | None = None,
                    progress: bool = True, precision: str = "auto") -> dict:
    from russ_sim.perception.vessel import load_vessel_segmenter
    from russ_sim.training.datasets import render_bmode_dataset
    from russ_sim.training.train_bmode import MIN_VESSEL_PX, centroid_errors

    data = render_bmode_dataset(n_sweeps, frames_per_sweep, seed, progress=progress,
                                probe_variants=((7, 60.0), (8, 58.0)))
    seg = load_vessel_segmenter(weights, precision)
    preds, times = [], []
    for im in data.images:
        t0 = time.perf_counter()
        preds.append(seg(im))
        times.append(1e3 * (time.perf_counter() - t0))
    out = centroid_errors(preds, data.masks)
    d = [dice(p, t) for p, t in zip(preds, data.masks) if t.sum() >= MIN_VESSEL_PX]
    out.update({"n_frames": int(len(data.images)), "n_sweeps": n_sweeps, "seed": seed, "dice_mean": float(np.mean(d)),
                "dice_std": float(np.std(d)), "ms_median": float(np.median(times[3:])), "weights": str(seg.path)})
    return out


# --- motion trigger -------------------------------------------------------------------

class TriggerRun(NamedTuple):
    name: str
    frames: int
    move_frame: int | None  # first frame of the phantom move (None: static)
    trigger_frame: int | None  # first frame the trigger fired
    min_score: float  # smallest min(C_d, slice C_d) seen before the move (or in the whole static run)

    def delay_s(self, fps: float) -> float | None:
        if self.move_frame is None or self.trigger_frame is None or self.trigger_frame < self.move_frame:
            return None
        return (self.trigger_frame - self.move_frame) / fps


MOVES: dict[str, tuple[np.ndarray, float]] = {  # world-frame translation (m), yaw (deg); the arm lies along world y
    "x +5 mm (across the arm)": (np.array([0.005, 0.0, 0.0]), 0.0),
    "x -5 mm (across the arm)": (np.array([-0.005, 0.0, 0.0]), 0.0),
    "y +5 mm (along the arm)": (np.array([0.0, 0.005, 0.0]), 0.0),
    "y -5 mm (along the arm)": (np.array([0.0, -0.005, 0.0]), 0.0),
    "yaw +3 deg": (np.zeros(3), 3.0),
    "yaw -3 deg": (np.zeros(3), -3.0),
}


class _SweepingScene:
    """Default scene; the probe slides back and forth along the arm in contact (IK)."""

    def __init__(self, period_s: float = 10.0, amplitude: float = 0.18) -> None:
        from russ_sim.phantom import ArmPhantom
        from russ_sim.scene import build_model, reset_to_home
        from russ_sim.sensors.camera import RGBDCamera
        from russ_sim.training.arm_scenes import ProbeIK

        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        reset_to_home(self.model, self.data)
        self.camera = RGBDCamera(self.model)
        self.ik = ProbeIK(self.model)
        self.phantom = ArmPhantom()
        self.period, self.amplitude = period_s, amplitude
        self.mocap = self.model.body("phantom").mocapid[0]
        self.pos0 = self.data.mocap_pos[self.mocap].copy()
        self.quat0 = self.data.mocap_quat[self.mocap].copy()
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, self.quat0)
        self.R_ph0 = R.reshape(3, 3)

    def set_phantom(self, offset: np.ndarray, yaw_deg: float) -> None:
        a = np.radians(yaw_deg)
        q = np.empty(4)
        mujoco.mju_mulQuat(q, np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)]), self.quat0)
        self.data.mocap_pos[self.mocap] = self.pos0 + offset
        self.data.mocap_quat[self.mocap] = q

    def set_robot(self, t: float) -> None:
        # The robot follows the planned path on the phantom where it was before any move
        # (as a scan does until the trigger stops it).
        x = self.amplitude * np.sin(2 * np.pi * t / self.period)
        point = self.R_ph0 @ np.array([x, 0.0, self.phantom.top_height(x, 0.0)[0, 0] - 0.002]) + self.pos0
        x_p = self.R_ph0[:, 0]
        z_p = np.array([0.0, 0.0, -1.0])
        self.ik.solve(self.data, point, np.column_stack([x_p, np.cross(z_p, x_p), z_p]), iters=30)

    def frame(self, t: float, rng: np.random.Generator) -> np.ndarray:
        self.set_robot(t)
        mujoco.mj_forward(self.model, self.data)
        return self.camera.capture(self.data, rng).rgb

    def close(self) -> None:
        self.camera.close()


def _score(check) -> float:
    vals = [v for v in (check.dice, check.dice_min_segment) if np.isfinite(v)]
    return min(vals) if vals else float("nan")


def trigger_scenarios(segmenter, config: MotionTriggerConfig = MotionTriggerConfig(), static_s: float = 20.0,
                      move_at_s: float = 0.6, after_s: float = 0.5, ramp_s: float = 0.1, fps: float = 30.0,
                      seed: int = 0, moves: dict | None = None, progress: bool = True) -> list[TriggerRun]:
    """Static run (no move: must not trigger) + one run per move (must trigger).
    segmenter None: the oracle (ground truth of this scenario's scene)."""
    from tqdm import tqdm

    from russ_sim.perception.segmenter import OracleSegmenter

    moves = MOVES if moves is None else moves
    scene = _SweepingScene()
    if segmenter is None:
        segmenter = OracleSegmenter(scene.camera, scene.data)
    rng = np.random.default_rng(seed)
    runs = []
    try:
        n = int(round(static_s * fps))
        trig = MotionTrigger(segmenter, config)
        first, lowest = None, np.inf
        scene.set_phantom(np.zeros(3), 0.0)
        for k in tqdm(range(n), desc="trigger: static scene, robot sweeping", disable=not progress, unit="frame"):
            c = trig.update(scene.frame(k / fps, rng))
            lowest = min(lowest, _score(c)) if np.isfinite(_score(c)) else lowest
            if c.triggered and first is None:
                first = k
        runs.append(TriggerRun("static, robot sweeping", n, None, first, float(lowest)))
        for i, (name, (offset, yaw)) in enumerate(moves.items()):
            trig = MotionTrigger(segmenter, config)
            k0 = int(round(move_at_s * fps))
            n = k0 + int(round(after_s * fps))
            t_start = (1.7 + 0.8 * i) % scene.period  # a different stretch of the sweep each time
            first, lowest = None, np.inf
            for k in range(n):
                s = np.clip((k - k0 + 1) / max(ramp_s * fps, 1.0), 0.0, 1.0)  # ramp over `ramp_s`
                scene.set_phantom(s * offset, s * yaw)
                c = trig.update(scene.frame(t_start + k / fps, rng))
                if k < k0 and np.isfinite(_score(c)):
                    lowest = min(lowest, _score(c))
                if c.triggered and first is None:
                    first = k
            runs.append(TriggerRun(name, n, k0, first, float(lowest)))
            if progress:
                r = runs[-1]
                print(f"  {name}: trigger at frame {r.trigger_frame} (move from frame {k0})", flush=True)
    finally:
        scene.close()
    return runs
