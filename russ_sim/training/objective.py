"""Losses, the paper's learning-rate schedule and the paper's augmentations.

Paper (Sec. III-C): pixel-wise MSE, Adam at lr 1e-3 divided by 10 when the loss changes
by less than 1e-4 over 10 steps, batch 4; augmentation by flips, brightness and
contrast. **(ours)** A "step" of the schedule is the mean training loss over
`window` iterations: a single batch's loss is too noisy to call a plateau on.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

LOSSES = ("mse", "bce", "dice", "bce+dice")


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """logits, target: (N, C, H, W); target in [0, 1] (soft coverage allowed)."""
    if kind not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {kind!r}")
    if kind == "mse":
        return F.mse_loss(torch.sigmoid(logits), target)
    loss = logits.new_zeros(())
    if "bce" in kind:
        loss = loss + F.binary_cross_entropy_with_logits(logits, target)
    if "dice" in kind:
        p = torch.sigmoid(logits)
        inter = (p * target).sum(dim=(2, 3))
        total = p.sum(dim=(2, 3)) + target.sum(dim=(2, 3))
        loss = loss + (1.0 - (2.0 * inter + 1.0) / (total + 1.0)).mean()
    return loss


class PlateauSchedule:
    """lr ÷ 10 when the windowed mean loss improved by < `threshold` for `patience` windows."""

    def __init__(self, optimizer: torch.optim.Optimizer, window: int = 25, patience: int = 10,
                 threshold: float = 1e-4, min_lr: float = 1e-6) -> None:
        self.window = window
        self._losses: list[float] = []
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", factor=0.1, patience=patience, threshold=threshold, threshold_mode="abs",
            min_lr=min_lr)
        self.optimizer = optimizer

    def step(self, loss: float) -> None:
        self._losses.append(loss)
        if len(self._losses) >= self.window:
            self.scheduler.step(sum(self._losses) / len(self._losses))
            self._losses.clear()

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])


class CosineSchedule:
    """lr from its start value down to `min_lr` along a half cosine over `total` iterations."""

    def __init__(self, optimizer: torch.optim.Optimizer, total: int, min_lr: float = 1e-5) -> None:
        self.optimizer = optimizer
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, total), eta_min=min_lr)

    def step(self, loss: float) -> None:  # same call as PlateauSchedule; the loss is not needed
        self.scheduler.step()

    @property
    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])


def augment(x: torch.Tensor, y: torch.Tensor, gen: torch.Generator, vflip_p: float = 0.2,
            brightness: float = 0.25, contrast: float = 0.25) -> tuple[torch.Tensor, torch.Tensor]:
    """Random horizontal (p = 0.5) / vertical flips of image and target together, and a
    brightness and contrast factor per image. x is centred (pixel/255 − 0.5)."""
    n = x.shape[0]
    x = x.clone()
    y = y.clone()
    for i in range(n):
        if torch.rand((), generator=gen) < 0.5:
            x[i], y[i] = x[i].flip(-1), y[i].flip(-1)
        if torch.rand((), generator=gen) < vflip_p:
            x[i], y[i] = x[i].flip(-2), y[i].flip(-2)
    b = 1.0 + (torch.rand(n, 1, 1, 1, generator=gen) * 2 - 1) * brightness
    c = 1.0 + (torch.rand(n, 1, 1, 1, generator=gen) * 2 - 1) * contrast
    pix = (x + 0.5) * b
    mean = pix.mean(dim=(1, 2, 3), keepdim=True)
    x = ((pix - mean) * c + mean).clamp_(0.0, 1.0) - 0.5
    return x, y
