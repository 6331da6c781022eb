"""Vessel (artery lumen) segmentation of B-mode frames and its centroid (paper Eq. 9).

`load_vessel_segmenter()` → callable B-mode (H×W uint8, rows = depth) → bool H×W lumen
mask. The frame is area-resized to the net's input, the logit map resized back
bilinearly and thresholded at 0; only the largest connected blob is kept (one artery
in the field of view), so a speckle false positive cannot pull the centroid.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from russ_sim.perception.bmode_unet import BModeUNet
from russ_sim.perception.checkpoint import WEIGHTS_DIR, CheckpointError, load_state, read_checkpoint
from russ_sim.perception.precision import inference_dtype

SHIPPED_VESSEL_WEIGHTS = WEIGHTS_DIR / "bmode_unet_vessel.pt"


def check_bmode(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a B-mode frame (H, W) uint8, got shape {image.shape} dtype {image.dtype}")
    return image


def bmode_input(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The frame as the net sees it: area-resized to size = (width, height), uint8."""
    image = check_bmode(image)
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


def bmode_tensor(images: np.ndarray) -> torch.Tensor:
    """(N, h, w) uint8 → (N, 1, h, w) float32 centred on 0."""
    return torch.from_numpy(np.ascontiguousarray(images))[:, None].float().mul_(1.0 / 255.0).sub_(0.5)


def largest_blob(mask: np.ndarray) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask.astype(bool)
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def vessel_centroid(mask: np.ndarray) -> tuple[float, float] | None:
    """(row, column) in pixels of the mask's centroid, None if the mask is empty."""
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return None
    return float(rows.mean()), float(cols.mean())


class VesselSegmenter:
    def __init__(self, path: Path, precision: str = "auto") -> None:
        self.dtype = inference_dtype(precision)  # bf16 on CPUs with AMX tiles (see precision.py)
        blob = read_checkpoint(path, "bmode_unet")
        cfg = blob["arch_config"]
        try:
            self.input_size = (int(cfg["input_width"]), int(cfg["input_height"]))
            model = BModeUNet(base=int(cfg["base"]), depth=int(cfg["depth"]), groups=int(cfg["groups"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path} has an unusable arch_config {cfg}: {exc}") from None
        load_state(model, blob, path)
        self.model = model.eval().to(self.dtype)
        self.path = Path(path)
        self.metrics = blob["metrics"]
        self.train_config = blob["train_config"]

    def _run(self, image: np.ndarray) -> torch.Tensor:
        return self.model(bmode_tensor(bmode_input(image, self.input_size)[None]).to(self.dtype)).float()

    @torch.inference_mode()
    def logits(self, image: np.ndarray) -> torch.Tensor:
        """(H, W) logit map at the frame's size."""
        image = check_bmode(image)
        return self._sample(self._run(image), image.shape, 1)[0, 0]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return largest_blob((self.logits(image) > 0).numpy())

    @torch.inference_mode()
    def masks(self, images, stride: int = 1, batch: int = 8) -> list[np.ndarray]:
        """`mask(image, stride)` of every image, the net run on `batch` images at a time:
        the same logits as batch 1, for 0.6× the time per image at batch 8 (measured, one
        core, bf16). For the frames of a finished sweep (the 3D volume is compounded after
        the scan)."""
        if not (isinstance(batch, (int, np.integer)) and batch >= 1):
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        if not (isinstance(stride, (int, np.integer)) and stride >= 1):
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        images = [check_bmode(im) for im in images]
        out: list[np.ndarray] = []
        for k in range(0, len(images), batch):
            chunk = images[k:k + batch]
            shape = chunk[0].shape
            if any(im.shape != shape for im in chunk):
                raise ValueError(f"images of one batch must share a shape, got {sorted({im.shape for im in chunk})}")
            x = torch.cat([bmode_tensor(bmode_input(im, self.input_size)[None]) for im in chunk]).to(self.dtype)
            z = self._sample(self.model(x).float(), shape, stride)
            out.extend(largest_blob((zi[0] > 0).numpy()) for zi in z)
        return out

    def _sample(self, logits: torch.Tensor, shape: tuple[int, int], stride: int) -> torch.Tensor:
        """(N, 1, h, w) logits at every `stride`-th pixel of an image of `shape` (see mask)."""
        H, W = shape
        if stride == 1:
            if logits.shape[-2:] == (H, W):
                return logits
            return torch.nn.functional.interpolate(logits, size=(H, W), mode="bilinear", align_corners=False)
        rows = np.arange(0, H, stride) + (stride - 1) / 2
        cols = np.arange(0, W, stride) + (stride - 1) / 2
        # grid_sample's normalised coordinates with align_corners=False: the same bilinear
        # mapping as interpolate(size=image.shape) at those pixels
        gy = torch.from_numpy((2 * rows + 1) / H - 1).float()
        gx = torch.from_numpy((2 * cols + 1) / W - 1).float()
        grid = torch.stack(torch.meshgrid(gy, gx, indexing="ij")[::-1], dim=-1)[None].expand(len(logits), -1, -1, -1)
        return torch.nn.functional.grid_sample(logits, grid, mode="bilinear", padding_mode="border", align_corners=False)

    @torch.inference_mode()
    def mask(self, image: np.ndarray, stride: int = 1) -> np.ndarray:
        """The vessel mask on every `stride`-th pixel, sampled at the centre of each
        stride × stride block (row r ↔ image row stride·r + (stride − 1)/2), the way
        tracked frames keep it: the logits are interpolated only there, not at full size
        and then thinned (a third of a frame's segmentation time on the twin)."""
        return self.masks([image], stride, batch=1)[0]


def load_vessel_segmenter(weights: str | Path | None = None, precision: str = "auto") -> VesselSegmenter:
    """The shipped B-mode vessel U-Net (or the checkpoint at `weights`); precision as
    in perception.precision ("auto": bf16 on CPUs with AMX tiles, else fp32)."""
    return VesselSegmenter(Path(weights) if weights is not None else SHIPPED_VESSEL_WEIGHTS, precision)
