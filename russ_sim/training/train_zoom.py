"""Train the zoomed forearm segmenter: a small locator net and the main UNet-VGG16 on a
window around the arm (`russ_sim.perception.segmenter.ZoomPipeline`).

Why (measured on validation renders, MODEL_CARD.md): the forearm target is ~0.6 % of a
512×384 frame, ~12 px across in a whole-frame 256×192 input, and 80 % of the
whole-frame net's wrong pixels lay within 2 px of the label's outline. The window puts
the main net at the camera's native scale (the forearm twice as many pixels across) at
a smaller input (224×160), so the same time buys twice the resolution where it matters.

  1. Locator: UNet-VGG16 (width 1/8) on the frame area-resized to 128×96, trained on
     the mask of all visible skin (coverage targets), BCE + soft Dice, from the arm net
     (from scratch the thin net learns too slowly: soft-Dice loss still 0.86 after 2000
     iterations at width 1/16).
  2. Windows: the trained locator's box on every training frame (what it will give at
     test time), its centre jittered by `jitter_px`, some windows zoomed out further
     (`p_zoom_out`, ×U(0.5, 1)) so that large or unlocated arms are seen too.
  3. Main net: from a whole-frame checkpoint (same width; a sub-pixel head is dropped),
     BCE + soft Dice on the window's target and robot masks, cosine learning rate.
Validation: the whole pipeline on separately rendered frames (`val_seed`), Dice at the
camera's resolution; the best one is kept.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from russ_sim.perception.checkpoint import load_state, read_checkpoint, save_checkpoint
from russ_sim.perception.dice import dice
from russ_sim.perception.segmenter import (
    VARIANTS,
    ZoomPipeline,
    input_tensor,
    locator_box,
    zoom_crop,
    zoom_window,
)
from russ_sim.perception.unet_vgg16 import (
    UNetVGG16,
    count_parameters,
    fuse_for_inference,
)
from russ_sim.training.datasets import DEFAULT_CACHE, FrameDataset, render_frame_dataset
from russ_sim.training.objective import (
    LOSSES,
    CosineSchedule,
    augment,
    segmentation_loss,
)
from russ_sim.training.train_segmenter import HELD_OUT_SEEDS


@dataclass(frozen=True)
class ZoomTrainConfig:
    variant: str = "forearm"
    data_seeds: tuple[int, ...] = (2, 4, 21, 22)  # n_images renders each, all for training
    n_images: int = 3000
    val_seed: int = 6
    val_images: int = 200
    crop_width: int = 224  # main net input (the window), multiples of 32
    crop_height: int = 160
    width: float = 0.125
    locator_width: float = 0.125
    locator_init: str | None = None  # start the locator from this UNet-VGG16 checkpoint's class 0 (the arm net)
    locator_input: tuple[int, int] = (128, 96)
    ref_width: int = 512  # the window's largest scale: that of a frame this wide (the camera's)
    margin: int = 12  # net pixels kept around the locator's box on each side
    min_share: float = 0.15  # locator blobs smaller than this share of the largest are ignored
    locator_iters: int = 1200
    locator_batch: int = 8
    locator_lr: float = 1e-3
    iters: int = 6000
    batch_size: int = 4
    lr: float = 3e-4
    lr_min: float = 1e-5
    jitter_px: float = 6.0
    p_zoom_out: float = 0.15
    loss: str = "bce+dice"
    val_every: int = 500
    seed: int = 0
    threads: int = 1
    cache: str = str(DEFAULT_CACHE)
    init_from: str | None = None  # whole-frame UNet-VGG16 checkpoint to start the main net from
    locator_from: str | None = None  # zoom checkpoint whose locator to reuse (skips step 1)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        for w, h in ((self.crop_width, self.crop_height), tuple(self.locator_input)):
            if w % 32 or h % 32 or w <= 0 or h <= 0:
                raise ValueError(f"net input sizes must be positive multiples of 32, got {w}x{h}")
        seeds = tuple(self.data_seeds)
        if len(set(seeds)) != len(seeds) or self.val_seed in seeds:
            raise ValueError(f"training seeds {seeds} must differ from each other and from val_seed {self.val_seed}")
        used = sorted(set(HELD_OUT_SEEDS) & {*seeds, self.val_seed})
        if used:
            raise ValueError(f"seeds {used} are held out for evaluation (eval-seg, tests); pick others")

    @property
    def zoom(self) -> dict:
        return {"locator_width": self.locator_width, "locator_input": list(self.locator_input),
                "ref_width": self.ref_width, "margin": self.margin, "min_share": self.min_share}


def _area(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


def _pipeline(main: torch.nn.Module, locator: torch.nn.Module, cfg: ZoomTrainConfig) -> ZoomPipeline:
    """Inference copies (fused, eval) of the two nets as LearnedSegmenter would build them."""
    return ZoomPipeline(fuse_for_inference(copy.deepcopy(main)), fuse_for_inference(copy.deepcopy(locator)),
                        (cfg.crop_width, cfg.crop_height), cfg.zoom)


@torch.inference_mode()
def evaluate_pipeline(pipe: ZoomPipeline, val: FrameDataset) -> dict:
    """Dice of the whole pipeline and how much of the target its windows hold."""
    d, inside = [], []
    for i in range(len(val.rgb)):
        rgb, lab = val.rgb[i], val.labels(i)
        d.append(dice((pipe.logits(rgb, slice(0, 1))[0] > 0).numpy(), lab[0]))
        win = pipe.window(rgb)
        cover = zoom_crop(lab[0].astype(np.float32), win, pipe.crop_size, pad=0.0).sum() * (1 / win.scale) ** 2
        inside.append(min(1.0, cover / max(lab[0].sum(), 1)))
    d, inside = np.asarray(d), np.asarray(inside)
    return {"val_dice_mean": float(d.mean()), "val_dice_std": float(d.std()), "val_dice_min": float(d.min()),
            "val_dice_median": float(np.median(d)), "target_in_window_mean": float(inside.mean()),
            "target_in_window_min": float(inside.min())}


def train_locator(cfg: ZoomTrainConfig, frames: list[FrameDataset], gen: torch.Generator,
                  progress: bool = True) -> UNetVGG16:
    size = tuple(cfg.locator_input)
    x = np.concatenate([np.stack([_area(im, size) for im in f.rgb]) for f in frames])
    y = np.concatenate([np.stack([np.round(_area(f.labels(i)[2].astype(np.float32), size) * 255)
                                  for i in range(len(f.rgb))]).astype(np.uint8) for f in frames])
    y = torch.from_numpy(y[:, None])
    net = UNetVGG16(width=cfg.locator_width, n_classes=1)
    if cfg.locator_init:  # the whole-arm net's features and its arm logit
        blob = read_checkpoint(Path(cfg.locator_init), "unet_vgg16")
        sd = {k: v[:1] if k.startswith("head.") else v for k, v in blob["state_dict"].items()
              if not k.startswith(("head_sub.", "locator."))}
        load_state(net, {**blob, "state_dict": sd}, Path(cfg.locator_init))
    else:
        net.init_head_bias([float(y.float().mean() / 255)])
    opt = torch.optim.Adam(net.parameters(), lr=cfg.locator_lr)
    sched = CosineSchedule(opt, cfg.locator_iters, cfg.lr_min)
    rng = np.random.default_rng(cfg.seed + 100)
    net.train()
    t0, losses = time.perf_counter(), []
    for it in range(cfg.locator_iters):
        idx = np.sort(rng.choice(len(x), cfg.locator_batch, replace=False))
        xb, yb = augment(input_tensor(x[idx]), y[idx].float() / 255.0, gen)
        loss = segmentation_loss(net(xb), yb, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step(loss.item())
        losses.append(loss.item())
        if progress and (it + 1) % 500 == 0:
            print(f"  locator {it + 1}/{cfg.locator_iters}: loss {np.mean(losses[-100:]):.4f}, "
                  f"{(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    return net.eval()


@torch.inference_mode()
def locator_boxes(locator: torch.nn.Module, frames: list[FrameDataset], cfg: ZoomTrainConfig) -> list:
    net = fuse_for_inference(copy.deepcopy(locator))
    size = tuple(cfg.locator_input)
    boxes = []
    for f in frames:
        W, H = f.full_size
        for s in range(0, len(f.rgb), 32):
            z = net(input_tensor(np.stack([_area(im, size) for im in f.rgb[s:s + 32]])).contiguous(
                memory_format=torch.channels_last))[:, 0].numpy()
            boxes += [locator_box(zi, (W, H), cfg.min_share) for zi in z]
    return boxes


def train_zoom_segmenter(cfg: ZoomTrainConfig, out: Path, progress: bool = True) -> dict:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    t_start = time.perf_counter()
    cache = Path(cfg.cache)
    frames = [render_frame_dataset(cfg.variant, cfg.n_images, s, cache, progress) for s in cfg.data_seeds]
    val = render_frame_dataset(cfg.variant, cfg.val_images, cfg.val_seed, cache, progress)
    W, H = frames[0].full_size
    crop = (cfg.crop_width, cfg.crop_height)

    if cfg.locator_from:
        blob = read_checkpoint(Path(cfg.locator_from), "unet_vgg16")
        locator = UNetVGG16(width=cfg.locator_width, n_classes=1)
        load_state(locator, {**blob, "state_dict": {k[8:]: v for k, v in blob["state_dict"].items()
                                                    if k.startswith("locator.")}}, Path(cfg.locator_from))
        locator.eval()
        print(f"train-zoom: locator from {cfg.locator_from}", flush=True)
    else:
        print(f"train-zoom: locator (width {cfg.locator_width}, {cfg.locator_input[0]}x{cfg.locator_input[1]}), "
              f"{cfg.locator_iters} iterations", flush=True)
        locator = train_locator(cfg, frames, gen, progress)
    t_loc = time.perf_counter() - t_start
    boxes = locator_boxes(locator, frames, cfg)
    crop_px = []
    for box, i in zip(locator_boxes(locator, [val], cfg), range(len(val.rgb))):
        win = zoom_window(box, (W, H), crop, cfg.ref_width, cfg.margin)
        lab = val.labels(i)[0].astype(np.float32)
        crop_px.append(zoom_crop(lab, win, crop, pad=0.0).sum() / win.scale ** 2 / max(lab.sum(), 1.0))
    print(f"train-zoom: locator on the validation frames: target in window {np.mean(crop_px):.4f} (min "
          f"{np.min(crop_px):.3f})", flush=True)
    index = [(k, j) for k, f in enumerate(frames) for j in range(len(f.rgb))]
    print(f"train-zoom: locator boxes on {len(index)} training frames ({sum(b is None for b in boxes)} without "
          f"a box), {t_loc / 60:.1f} min so far", flush=True)

    main = UNetVGG16(width=cfg.width, n_classes=2)
    if cfg.init_from:
        blob = read_checkpoint(Path(cfg.init_from), "unet_vgg16")
        sd = {k: v for k, v in blob["state_dict"].items() if not k.startswith(("head_sub.", "locator."))}
        load_state(main, {**blob, "state_dict": sd}, Path(cfg.init_from))
    opt = torch.optim.Adam(main.parameters(), lr=cfg.lr)
    sched = CosineSchedule(opt, cfg.iters, cfg.lr_min)
    arch_config = {"width": cfg.width, "n_classes": 2, "classes": [cfg.variant, "robot"],
                   "input_width": cfg.crop_width, "input_height": cfg.crop_height, "variant": cfg.variant,
                   "out_scale": 1, "zoom": cfg.zoom}
    rng = np.random.default_rng(cfg.seed + 1)

    def sample(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        xs, ys = [], []
        for i in rng.choice(len(index), n, replace=False):
            k, j = index[i]
            box = boxes[i]
            if box is not None and cfg.jitter_px > 0:
                dx, dy = rng.normal(0.0, cfg.jitter_px, 2)
                box = (box[0] + dx, box[1] + dy, box[2] + dx, box[3] + dy)
            ref = cfg.ref_width * (rng.uniform(0.5, 1.0) if rng.random() < cfg.p_zoom_out else 1.0)
            win = zoom_window(box, (W, H), crop, ref, cfg.margin)
            lab = frames[k].labels(j)[:2].transpose(1, 2, 0).astype(np.float32)
            xs.append(zoom_crop(frames[k].rgb[j], win, crop))
            ys.append(zoom_crop(lab, win, crop, pad=0.0).transpose(2, 0, 1))
        return input_tensor(np.stack(xs)), torch.from_numpy(np.stack(ys))

    print(f"train-zoom: main net width {cfg.width} ({count_parameters(main) / 1e6:.2f} M params), window "
          f"{crop[0]}x{crop[1]}, {cfg.iters} iterations, lr {cfg.lr:g} (cosine), init {cfg.init_from}", flush=True)
    history, best, metrics, losses = [], -1.0, {}, []
    t0 = time.perf_counter()
    main.train()
    for it in range(1, cfg.iters + 1):
        x, y = augment(*sample(cfg.batch_size), gen)
        loss = segmentation_loss(main(x), y, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step(loss.item())
        losses.append(loss.item())
        if it % cfg.val_every == 0 or it == cfg.iters:
            main.eval()
            row = {"iterations": it, "train_loss": float(np.mean(losses[-200:])), "lr": sched.lr,
                   **evaluate_pipeline(_pipeline(main, locator, cfg), val), "wall_s": time.perf_counter() - t0}
            main.train()
            history.append(row)
            print(f"  iteration {it}: train loss {row['train_loss']:.4f}, lr {row['lr']:.1e}, validation Dice "
                  f"{row['val_dice_mean']:.4f} ± {row['val_dice_std']:.4f} (median {row['val_dice_median']:.4f}, "
                  f"min {row['val_dice_min']:.3f}; target in window {row['target_in_window_mean']:.4f}, min "
                  f"{row['target_in_window_min']:.3f}), {row['wall_s'] / 60:.1f} min", flush=True)
            if row["val_dice_mean"] > best:
                best = row["val_dice_mean"]
                metrics = {**row, "history": history, "n_train": len(index), "n_val_scored": len(val.rgb),
                           "parameters": count_parameters(main), "locator_parameters": count_parameters(locator),
                           "locator_wall_s": t_loc}
                sd = {**main.state_dict(), **{f"locator.{k}": v for k, v in locator.state_dict().items()}}
                save_checkpoint(out, arch="unet_vgg16", arch_config=arch_config, state_dict=sd,
                                train_config=asdict(cfg), metrics=metrics)
                print(f"  saved {out} (best so far)", flush=True)
            else:  # the returned metrics carry the whole run's history
                metrics["history"] = history
    return metrics


def main(argv: list[str] | None = None) -> int:
    """`python -m russ_sim.training.train_zoom --out FILE [--init-from CKPT] [...]`"""
    import argparse

    p = argparse.ArgumentParser(prog="python -m russ_sim.training.train_zoom", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="checkpoint file to write (the best validation one)")
    p.add_argument("--init-from", default=None, help="whole-frame UNet-VGG16 checkpoint for the main net")
    p.add_argument("--locator-from", default=None, help="zoom checkpoint whose locator to reuse")
    p.add_argument("--locator-init", default=None, help="UNet-VGG16 checkpoint (class 0) to train the locator from")
    p.add_argument("--data-seeds", default="2,4,21,22", help="comma list of render seeds (3000 frames each)")
    p.add_argument("--val-seed", type=int, default=6)
    p.add_argument("--crop-width", type=int, default=ZoomTrainConfig.crop_width, help="window (main net input) width")
    p.add_argument("--crop-height", type=int, default=ZoomTrainConfig.crop_height)
    p.add_argument("--iters", type=int, default=ZoomTrainConfig.iters)
    p.add_argument("--locator-iters", type=int, default=ZoomTrainConfig.locator_iters)
    p.add_argument("--lr", type=float, default=ZoomTrainConfig.lr)
    p.add_argument("--val-every", type=int, default=ZoomTrainConfig.val_every)
    p.add_argument("--images", type=int, default=ZoomTrainConfig.n_images)
    p.add_argument("--val-images", type=int, default=ZoomTrainConfig.val_images)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    try:
        cfg = ZoomTrainConfig(data_seeds=tuple(int(s) for s in a.data_seeds.split(",")), val_seed=a.val_seed,
                              crop_width=a.crop_width, crop_height=a.crop_height,
                              iters=a.iters, locator_iters=a.locator_iters, lr=a.lr, val_every=a.val_every,
                              n_images=a.images, val_images=a.val_images, threads=a.threads, init_from=a.init_from,
                              locator_from=a.locator_from, locator_init=a.locator_init)
    except ValueError as exc:
        raise SystemExit(f"train_zoom: {exc}") from None
    t0 = time.perf_counter()
    m = train_zoom_segmenter(cfg, Path(a.out), progress=not a.quiet)
    print(f"train_zoom: best validation Dice {m['val_dice_mean']:.4f} ± {m['val_dice_std']:.4f} after "
          f"{m['iterations']} iterations -> {a.out} ({(time.perf_counter() - t0) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
