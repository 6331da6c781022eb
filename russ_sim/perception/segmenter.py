"""Arm segmentation of camera frames: the shipped UNet-VGG16 and two ablation backends.

Backends (`load_arm_segmenter(backend=…)`):
  * "learned" (default): the shipped UNet-VGG16 (or any checkpoint). The frame is
    area-resized to the net's input, the logits are resized back bilinearly (sub-pixel
    edges) and thresholded at 0. The net also segments the robot, which the motion
    trigger uses to ignore what the robot occludes.
  * "oracle": the ground-truth segmentation of the MuJoCo state (for ablations only; it
    needs the camera and the data, and ignores the pixels it is given).
  * "threshold": a non-learned baseline — an HSV colour box around skin tones, a
    morphological opening and the largest connected component — so that the network's
    benefit is measured, not assumed. It has no robot mask.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, NamedTuple

import cv2
import numpy as np
import torch

from russ_sim.perception.checkpoint import WEIGHTS_DIR, CheckpointError, load_state, read_checkpoint
from russ_sim.perception.unet_vgg16 import UNetVGG16, fuse_for_inference

VARIANTS = ("arm", "forearm")
BACKENDS = ("learned", "oracle", "threshold")
SHIPPED_WEIGHTS = {v: WEIGHTS_DIR / f"unet_vgg16_{v}.pt" for v in VARIANTS}


class SegmentationMasks(NamedTuple):
    arm: np.ndarray  # (H, W) bool, the variant's target (arm or forearm)
    robot: np.ndarray | None  # (H, W) bool, robot + probe; None if the backend cannot tell


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB frame (H, W, 3) uint8, got shape {rgb.shape} dtype {rgb.dtype}")
    if rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise ValueError(f"RGB frame too small: {rgb.shape[1]}x{rgb.shape[0]}")
    return rgb


def to_network_input(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The frame as the net sees it: area-resized to size = (width, height), uint8.
    Training renders go through this same function."""
    rgb = check_rgb(rgb)
    if (rgb.shape[1], rgb.shape[0]) == tuple(size):
        return rgb
    return cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)


def input_tensor(images: np.ndarray) -> torch.Tensor:
    """(N, h, w, 3) uint8 → (N, 3, h, w) float32 centred on 0 (pixel/255 − 0.5)."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    return x.mul_(1.0 / 255.0).sub_(0.5)


class LearnedSegmenter:
    """UNet-VGG16 from a checkpoint. Call with an RGB frame → bool arm mask of its size."""

    def __init__(self, path: Path) -> None:
        blob = read_checkpoint(path, "unet_vgg16")
        cfg = blob["arch_config"]
        try:
            self.input_size = (int(cfg["input_width"]), int(cfg["input_height"]))
            model = UNetVGG16(width=float(cfg["width"]), n_classes=int(cfg["n_classes"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path} has an unusable arch_config {cfg}: {exc}") from None
        load_state(model, blob, path)
        self.model = fuse_for_inference(model)
        self.variant = str(cfg.get("variant", "arm"))
        self.path = Path(path)
        self.metrics = blob["metrics"]
        self.train_config = blob["train_config"]

    @torch.inference_mode()
    def logits(self, rgb: np.ndarray, classes: slice = slice(None)) -> torch.Tensor:
        """(n_classes, H, W) logits at the frame's size (only `classes` are resized)."""
        rgb = check_rgb(rgb)
        x = input_tensor(to_network_input(rgb, self.input_size)[None]).contiguous(memory_format=torch.channels_last)
        out = self.model(x)[:, classes].contiguous()  # plain layout: 8x faster to resize than channels-last
        if out.shape[-2:] != rgb.shape[:2]:
            out = torch.nn.functional.interpolate(out, size=rgb.shape[:2], mode="bilinear", align_corners=False)
        return out[0]

    def masks(self, rgb: np.ndarray) -> SegmentationMasks:
        z = self.logits(rgb) > 0
        return SegmentationMasks(z[0].numpy(), z[1].numpy() if z.shape[0] > 1 else None)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        return (self.logits(rgb, slice(0, 1))[0] > 0).numpy()


class ThresholdSegmenter:
    """HSV colour box around skin tones + opening + largest component (no learning)."""

    def __init__(self, variant: str = "arm") -> None:
        self.variant = variant
        # OpenCV HSV, H in [0, 180). Under the scene's lights the phantom skin renders at
        # H 11–32, S 17–76, V 164–255 (5–95 %, default scene); the white table has S ≈ 0,
        # the board S ≈ 130. Human skin tones reach higher saturation and lower value.
        if variant == "arm":
            self.lo, self.hi = np.array([8, 12, 130]), np.array([35, 110, 255])
        else:
            self.lo, self.hi = np.array([0, 12, 50]), np.array([35, 200, 255])

    def masks(self, rgb: np.ndarray) -> SegmentationMasks:
        rgb = check_rgb(rgb)
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        m = cv2.inRange(hsv, self.lo, self.hi)
        k = max(3, int(round(rgb.shape[1] / 170)) | 1)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((k, k), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n <= 1:
            return SegmentationMasks(np.zeros(rgb.shape[:2], dtype=bool), None)
        biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        return SegmentationMasks(lab == biggest, None)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        return self.masks(rgb).arm


class OracleSegmenter:
    """Ground truth from the MuJoCo state (ablations only): needs the camera and data."""

    def __init__(self, camera, data) -> None:
        if camera is None or data is None:
            raise ValueError("backend 'oracle' needs camera=RGBDCamera(...) and data=MjData (the ground-truth state)")
        self.camera = camera
        self.data = data
        self.variant = "arm"

    def masks(self, rgb: np.ndarray) -> SegmentationMasks:
        from russ_sim.sensors.camera import SEG_CLASSES

        rgb = check_rgb(rgb)
        seg = self.camera.render_segmentation(self.data)
        if seg.shape != rgb.shape[:2]:
            seg = cv2.resize(seg, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_NEAREST)
        return SegmentationMasks(seg == SEG_CLASSES["arm"], seg == SEG_CLASSES["robot"])

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        return self.masks(rgb).arm


Segmenter = Callable[[np.ndarray], np.ndarray]


def load_arm_segmenter(variant: str = "arm", backend: str = "learned", *, weights: str | Path | None = None,
                       camera=None, data=None) -> LearnedSegmenter | ThresholdSegmenter | OracleSegmenter:
    """A callable RGB (H×W×3 uint8, any size) → bool H×W mask of the arm (variant "arm")
    or of the forearm distal to the elbow tape (variant "forearm"). Its `masks(rgb)`
    also gives the robot mask where the backend has one.

    weights: a checkpoint path for backend "learned" (default: the shipped one of the
    variant). camera, data: the RGBDCamera and MjData the "oracle" backend reads.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "learned":
        seg = LearnedSegmenter(Path(weights) if weights is not None else SHIPPED_WEIGHTS[variant])
        if seg.variant != variant:
            raise CheckpointError(f"checkpoint {seg.path} is for variant {seg.variant!r}, asked for {variant!r}")
        return seg
    if weights is not None:
        raise ValueError(f"weights only apply to backend 'learned', not {backend!r}")
    if backend == "threshold":
        return ThresholdSegmenter(variant)
    if variant != "arm":
        raise ValueError("backend 'oracle' knows the whole arm only (variant 'arm'); the forearm label needs the tape")
    return OracleSegmenter(camera, data)
