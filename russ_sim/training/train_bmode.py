"""Train the B-mode vessel U-Net (GroupNorm) on rendered sweeps; checkpoint with config + metrics.

Paper (Eq. 9 step): batch 10, Adam lr 1e-3, 10 epochs, 9:1 split, 3369 images. Here the
split is by sweep (frames of one sweep are near-duplicates), and the score is the
vessel centroid error in mm (0.1 mm per pixel) on the validation frames that show the
vessel, plus the false-detection rate on frames that do not.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from russ_sim.perception.bmode_unet import BModeUNet
from russ_sim.perception.checkpoint import save_checkpoint
from russ_sim.perception.dice import dice
from russ_sim.perception.unet_vgg16 import count_parameters
from russ_sim.perception.vessel import bmode_input, bmode_tensor, largest_blob, vessel_centroid
from russ_sim.training.datasets import DEFAULT_CACHE, BModeDataset, render_bmode_dataset, soft_target
from russ_sim.training.objective import LOSSES, PlateauSchedule, segmentation_loss

PIXEL_MM = 0.1  # 37.5 mm / 375 px laterally, 55 mm / 550 px in depth
MIN_VESSEL_PX = 200  # frames with fewer ground-truth lumen pixels count as "vessel not in view"


@dataclass(frozen=True)
class BModeTrainConfig:
    base: int = 8
    depth: int = 4
    groups: int = 4
    input_width: int = 96
    input_height: int = 144
    n_sweeps: int = 48
    frames_per_sweep: int = 25
    data_seed: int = 11
    val_fraction: float = 0.1
    epochs: int = 6
    max_iters: int | None = None
    batch_size: int = 10
    lr: float = 1e-3
    loss: str = "bce+dice"
    plateau_window: int = 10
    plateau_patience: int = 10
    plateau_threshold: float = 1e-4
    seed: int = 0
    threads: int = 1
    cache: str = str(DEFAULT_CACHE)

    def __post_init__(self) -> None:
        m = 2**self.depth
        if self.input_width % m or self.input_height % m:
            raise ValueError(f"input size must be multiples of {m}, got {self.input_width}x{self.input_height}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if not (0 < self.val_fraction < 1):
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")


def centroid_errors(masks_pred: list[np.ndarray], masks_true: np.ndarray) -> dict:
    """Centroid error (mm) on frames showing the vessel; detection rates."""
    errors, missed, false_pos, n_absent = [], 0, 0, 0
    for pred, true in zip(masks_pred, masks_true):
        c_pred = vessel_centroid(pred)
        if true.sum() < MIN_VESSEL_PX:
            n_absent += 1
            false_pos += int(pred.sum() >= MIN_VESSEL_PX)
            continue
        c_true = vessel_centroid(true)
        if c_pred is None:
            missed += 1
            continue
        errors.append(PIXEL_MM * float(np.hypot(c_pred[0] - c_true[0], c_pred[1] - c_true[1])))
    e = np.asarray(errors) if errors else np.array([np.inf])
    return {"centroid_error_median_mm": float(np.median(e)), "centroid_error_p90_mm": float(np.percentile(e, 90)),
            "centroid_error_max_mm": float(e.max()), "n_with_vessel": len(errors) + missed, "missed": missed,
            "n_without_vessel": n_absent, "false_detections": false_pos}


def predict_masks(model: torch.nn.Module, images: np.ndarray, size: tuple[int, int], batch: int = 16) -> list[np.ndarray]:
    H, W = images.shape[1:]
    out = []
    model.eval()
    with torch.inference_mode():
        for s in range(0, len(images), batch):
            x = bmode_tensor(np.stack([bmode_input(im, size) for im in images[s:s + batch]]))
            z = torch.nn.functional.interpolate(model(x), size=(H, W), mode="bilinear", align_corners=False)
            out += [largest_blob(m) for m in (z[:, 0] > 0).numpy()]
    return out


def train_bmode(cfg: BModeTrainConfig, out: Path, progress: bool = True) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    size = (cfg.input_width, cfg.input_height)
    data: BModeDataset = render_bmode_dataset(cfg.n_sweeps, cfg.frames_per_sweep, cfg.data_seed, Path(cfg.cache),
                                              progress)
    sweeps = np.random.default_rng(cfg.seed).permutation(cfg.n_sweeps)
    n_val = max(1, int(round(cfg.val_fraction * cfg.n_sweeps)))
    val = np.isin(data.sweep, sweeps[:n_val])
    val_idx, train_idx = np.nonzero(val)[0], np.nonzero(~val)[0]
    inputs = np.stack([bmode_input(im, size) for im in data.images])
    targets = torch.from_numpy(np.stack([soft_target(m, size) for m in data.masks]))

    model = BModeUNet(cfg.base, cfg.depth, cfg.groups)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    schedule = PlateauSchedule(opt, cfg.plateau_window, cfg.plateau_patience, cfg.plateau_threshold)
    arch_config = {"base": cfg.base, "depth": cfg.depth, "groups": cfg.groups, "input_width": cfg.input_width,
                   "input_height": cfg.input_height}
    steps = len(train_idx) // cfg.batch_size
    total = cfg.epochs * steps if cfg.max_iters is None else min(cfg.max_iters, cfg.epochs * steps)
    print(f"train-bmode: U-Net base {cfg.base}, depth {cfg.depth}, GroupNorm({cfg.groups}) "
          f"({count_parameters(model) / 1e6:.2f} M params), input {size[0]}x{size[1]}, {len(train_idx)} train / "
          f"{len(val_idx)} val frames ({cfg.n_sweeps - n_val} / {n_val} sweeps), {total} iterations, loss {cfg.loss}",
          flush=True)
    history, best, it, metrics = [], np.inf, 0, {}
    t0 = time.perf_counter()
    for epoch in range(cfg.epochs):
        if it >= total:
            break
        model.train()
        order = np.random.default_rng(cfg.seed + 1 + epoch).permutation(train_idx)
        losses = []
        bar = tqdm(range(min(steps, total - it)), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress, unit="it")
        for s in bar:
            idx = np.sort(order[s * cfg.batch_size:(s + 1) * cfg.batch_size])
            x, y = bmode_tensor(inputs[idx]), targets[idx][:, None].float() / 255.0
            flip = torch.rand(len(idx), generator=gen) < 0.5  # lateral flip: the image plane has no handedness
            x[flip], y[flip] = x[flip].flip(-1), y[flip].flip(-1)
            gain = 1.0 + (torch.rand(len(idx), 1, 1, 1, generator=gen) * 2 - 1) * 0.2
            x = ((x + 0.5) * gain).clamp_(0, 1) - 0.5
            loss = segmentation_loss(model(x), y, cfg.loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss))
            schedule.step(losses[-1])
            it += 1
            if s % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-30:]):.4f}", lr=f"{schedule.lr:.0e}")
        pred = predict_masks(model, data.images[val_idx], size)
        scores = centroid_errors(pred, data.masks[val_idx])
        d = np.array([dice(p, t) for p, t in zip(pred, data.masks[val_idx]) if t.sum() >= MIN_VESSEL_PX])
        row = {"epoch": epoch + 1, "iterations": it, "train_loss": float(np.mean(losses[-50:])), "lr": schedule.lr,
               "val_dice_mean": float(d.mean()) if d.size else float("nan"), **scores,
               "wall_s": time.perf_counter() - t0}
        history.append(row)
        print(f"  epoch {row['epoch']}: train loss {row['train_loss']:.4f}, validation Dice {row['val_dice_mean']:.4f}, "
              f"centroid error median {row['centroid_error_median_mm']:.3f} mm (p90 "
              f"{row['centroid_error_p90_mm']:.3f}), missed {row['missed']}/{row['n_with_vessel']}, false "
              f"{row['false_detections']}/{row['n_without_vessel']}, {row['wall_s'] / 60:.1f} min", flush=True)
        if row["centroid_error_median_mm"] < best:
            best = row["centroid_error_median_mm"]
            metrics = {**row, "history": history, "n_train": int(len(train_idx)), "n_val": int(len(val_idx)),
                       "parameters": count_parameters(model)}
            save_checkpoint(out, arch="bmode_unet", arch_config=arch_config, state_dict=model.state_dict(),
                            train_config=asdict(cfg), metrics=metrics)
            print(f"  saved {out} (best so far)", flush=True)
    return metrics
