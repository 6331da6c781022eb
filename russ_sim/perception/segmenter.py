"""Arm segmentation of camera frames: the shipped UNet-VGG16 and two ablation backends.

Backends (`load_arm_segmenter(backend=…)`):
  * "learned" (default): the shipped UNet-VGG16 (or any checkpoint). The frame is
    area-resized to the net's input, the logits are resized back bilinearly (sub-pixel
    edges) and thresholded at 0. The net also segments the robot, which the motion
    trigger uses to ignore what the robot occludes.
    A checkpoint with a "zoom" section (the shipped forearm one) first finds the arm with
    a small locator net on a 128×96 copy of the frame, then runs the main net on a window
    around it at up to the camera's native scale (`zoom_window`): the thin forearm is
    twice as many pixels across as in a whole-frame 256×192 input, for the same time.
    Outside the window the mask is False.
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
from russ_sim.perception.precision import FrozenNet, inference_dtype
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


def run_net(net: Callable[[torch.Tensor], torch.Tensor], images: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    """Logits (N, C, h, w) float32 of `net` (a module or a FrozenNet, held in `dtype`,
    channels-last) for (N, h, w, 3) uint8."""
    return net(input_tensor(images).to(dtype).contiguous(memory_format=torch.channels_last)).float()


class ZoomWindow(NamedTuple):
    """Where the main net looks: the frame area-resized to `scaled_size` (w, h), then the
    crop whose top-left corner is (x0, y0) in it (parts outside are padded)."""

    scale: float  # net-input pixels per frame pixel
    x0: int
    y0: int
    scaled_size: tuple[int, int]


ZOOM_PAD = 128  # RGB value of padding outside the frame (mid-grey: 0 after input_tensor's centring)
ZOOM_OUTSIDE_LOGIT = -20.0  # logit given to every pixel the window does not cover


def zoom_window(bbox: tuple[float, float, float, float] | None, frame_size: tuple[int, int],
                crop_size: tuple[int, int], ref_width: int, margin: int) -> ZoomWindow:
    """The window of size `crop_size` (net input) centred on `bbox` (x0, y0, x1, y1 in
    frame pixels), at the scale of a `ref_width`-wide frame (the training camera's) or
    smaller if the box plus `margin` (net pixels) on each side would not fit; bbox None:
    the whole frame. Inside the scaled frame when it fits."""
    W, H = frame_size
    cw, ch = crop_size
    if bbox is None:
        s, cx, cy = min(cw / W, ch / H), W / 2, H / 2
    else:
        bx0, by0, bx1, by1 = bbox
        s = min(ref_width / W, (cw - 2 * margin) / max(bx1 - bx0, 1.0), (ch - 2 * margin) / max(by1 - by0, 1.0))
        cx, cy = (bx0 + bx1) / 2, (by0 + by1) / 2
    sw, sh = max(1, int(round(W * s))), max(1, int(round(H * s)))
    x0 = int(round(cx * sw / W - cw / 2))
    y0 = int(round(cy * sh / H - ch / 2))
    x0 = min(max(x0, 0), sw - cw) if sw >= cw else -((cw - sw) // 2)
    y0 = min(max(y0, 0), sh - ch) if sh >= ch else -((ch - sh) // 2)
    return ZoomWindow(float(s), x0, y0, (sw, sh))


def zoom_crop(image: np.ndarray, win: ZoomWindow, crop_size: tuple[int, int], pad: float = ZOOM_PAD) -> np.ndarray:
    """The window of `image` (H, W[, C]; uint8 or float) area-resized to win.scaled_size."""
    cw, ch = crop_size
    sw, sh = win.scaled_size
    scaled = image if (image.shape[1], image.shape[0]) == (sw, sh) else cv2.resize(image, (sw, sh),
                                                                                   interpolation=cv2.INTER_AREA)
    xa, ya = max(win.x0, 0), max(win.y0, 0)
    xb, yb = min(win.x0 + cw, sw), min(win.y0 + ch, sh)
    if (xa, ya, xb, yb) == (win.x0, win.y0, win.x0 + cw, win.y0 + ch):
        return scaled[ya:yb, xa:xb]
    out = np.full((ch, cw) + image.shape[2:], pad, dtype=image.dtype)
    if xb > xa and yb > ya:
        out[ya - win.y0:yb - win.y0, xa - win.x0:xb - win.x0] = scaled[ya:yb, xa:xb]
    return out


def locator_box(logits: np.ndarray, frame_size: tuple[int, int], min_share: float) -> tuple | None:
    """Box (x0, y0, x1, y1, frame pixels) around the locator's skin blobs (logits > 0 on
    its grid) of at least `min_share` of the largest one's area; None if there are none."""
    m = (logits > 0).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return None
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = stats[1:][area >= min_share * area.max()]
    x0, y0 = keep[:, cv2.CC_STAT_LEFT].min(), keep[:, cv2.CC_STAT_TOP].min()
    x1 = (keep[:, cv2.CC_STAT_LEFT] + keep[:, cv2.CC_STAT_WIDTH]).max()
    y1 = (keep[:, cv2.CC_STAT_TOP] + keep[:, cv2.CC_STAT_HEIGHT]).max()
    fx, fy = frame_size[0] / m.shape[1], frame_size[1] / m.shape[0]
    return (float(x0 * fx), float(y0 * fy), float(x1 * fx), float(y1 * fy))


class ZoomPipeline:
    """Locator net → window → main net → logits at the frame's size (see the module doc).
    Both nets must be in eval mode; `zoom` is the checkpoint's arch_config["zoom"]."""

    def __init__(self, main: torch.nn.Module, locator: torch.nn.Module, crop_size: tuple[int, int], zoom: dict,
                 dtype: torch.dtype = torch.float32) -> None:
        self.main, self.locator = main, locator
        self.dtype = dtype
        self.crop_size = tuple(crop_size)
        self.locator_size = tuple(int(v) for v in zoom["locator_input"])
        self.ref_width = int(zoom["ref_width"])
        self.margin = int(zoom["margin"])
        self.min_share = float(zoom["min_share"])

    def _run(self, net: torch.nn.Module, image: np.ndarray) -> torch.Tensor:
        return run_net(net, image[None], self.dtype)[0]

    @torch.inference_mode()
    def window(self, rgb: np.ndarray) -> ZoomWindow:
        z = self._run(self.locator, to_network_input(rgb, self.locator_size))[0].numpy()
        box = locator_box(z, (rgb.shape[1], rgb.shape[0]), self.min_share)
        return zoom_window(box, (rgb.shape[1], rgb.shape[0]), self.crop_size, self.ref_width, self.margin)

    @torch.inference_mode()
    def logits(self, rgb: np.ndarray, classes: slice = slice(None)) -> torch.Tensor:
        win = self.window(rgb)
        out = self._run(self.main, zoom_crop(rgb, win, self.crop_size))[classes]
        cw, ch = self.crop_size
        sw, sh = win.scaled_size
        canvas = torch.full((out.shape[0], sh, sw), ZOOM_OUTSIDE_LOGIT)
        xa, ya, xb, yb = max(win.x0, 0), max(win.y0, 0), min(win.x0 + cw, sw), min(win.y0 + ch, sh)
        if xb > xa and yb > ya:
            canvas[:, ya:yb, xa:xb] = out[:, ya - win.y0:yb - win.y0, xa - win.x0:xb - win.x0]
        if (sw, sh) != (rgb.shape[1], rgb.shape[0]):
            canvas = torch.nn.functional.interpolate(canvas[None], size=rgb.shape[:2], mode="bilinear",
                                                     align_corners=False)[0]
        return canvas


class LearnedSegmenter:
    """UNet-VGG16 from a checkpoint. Call with an RGB frame → bool arm mask of its size."""

    def __init__(self, path: Path, precision: str = "auto") -> None:
        self.dtype = inference_dtype(precision)  # bf16 on CPUs with AMX tiles (see precision.py)
        blob = read_checkpoint(path, "unet_vgg16")
        cfg = blob["arch_config"]
        zoom = cfg.get("zoom")
        try:
            self.input_size = (int(cfg["input_width"]), int(cfg["input_height"]))
            model = UNetVGG16(width=float(cfg["width"]), n_classes=int(cfg["n_classes"]),
                              out_scale=int(cfg.get("out_scale", 1)))
            locator = UNetVGG16(width=float(zoom["locator_width"]), n_classes=1) if zoom is not None else None
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path} has an unusable arch_config {cfg}: {exc}") from None
        sd = blob["state_dict"]
        load_state(model, {**blob, "state_dict": {k: v for k, v in sd.items() if not k.startswith("locator.")}}, path)
        self.model = fuse_for_inference(model).to(self.dtype)
        self._net = FrozenNet(self.model, self.dtype)  # bf16: a frozen graph, the same logits (precision.py)
        self.zoom: ZoomPipeline | None = None
        if locator is not None:
            load_state(locator, {**blob, "state_dict": {k[8:]: v for k, v in sd.items() if k.startswith("locator.")}},
                       path)
            try:
                self.zoom = ZoomPipeline(self._net, FrozenNet(fuse_for_inference(locator).to(self.dtype), self.dtype),
                                         self.input_size, zoom, self.dtype)
            except (KeyError, TypeError, ValueError) as exc:
                raise CheckpointError(f"checkpoint {path} has an unusable zoom config {zoom}: {exc}") from None
        self.variant = str(cfg.get("variant", "arm"))
        self.path = Path(path)
        self.metrics = blob["metrics"]
        self.train_config = blob["train_config"]

    @torch.inference_mode()
    def logits(self, rgb: np.ndarray, classes: slice = slice(None)) -> torch.Tensor:
        """(n_classes, H, W) logits at the frame's size (only `classes` are resized)."""
        rgb = check_rgb(rgb)
        if self.zoom is not None:
            return self.zoom.logits(rgb, classes)
        out = run_net(self._net, to_network_input(rgb, self.input_size)[None], self.dtype)
        out = out[:, classes].contiguous()  # plain layout: 8x faster to resize than channels-last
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
                       camera=None, data=None, precision: str = "auto"
                       ) -> LearnedSegmenter | ThresholdSegmenter | OracleSegmenter:
    """A callable RGB (H×W×3 uint8, any size) → bool H×W mask of the arm (variant "arm")
    or of the forearm distal to the elbow tape (variant "forearm"). Its `masks(rgb)`
    also gives the robot mask where the backend has one.

    weights: a checkpoint path for backend "learned" (default: the shipped one of the
    variant). camera, data: the RGBDCamera and MjData the "oracle" backend reads.
    precision: "auto" (bf16 on CPUs with AMX tiles, else fp32), "fp32" or "bf16"
    (used by backend "learned", checked for all; see perception.precision).
    """
    inference_dtype(precision)  # a bad value is an error whatever the backend
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "learned":
        seg = LearnedSegmenter(Path(weights) if weights is not None else SHIPPED_WEIGHTS[variant], precision)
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
