"""Rendered, labelled datasets cached on disk (never in the repository).

Arm datasets: for each sample the net input (frame area-resized by the inference code's
own `to_network_input`), soft targets (label coverage of each input pixel, 0–255; the
pixel-wise MSE then learns edges below the input's pixel) and the full-resolution
labels (bit-packed) on which Dice is measured. B-mode datasets: images and vessel
masks at the probe's 550 × 375 pixels.

A dataset is a folder of .npy files plus meta.json; a folder whose meta matches the
request is reused, anything else is rendered anew and written atomically (temporary
folder, then rename).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

DEFAULT_CACHE = Path(os.environ.get("RUSS_SIM_DATA", Path(tempfile.gettempdir()) / "russ_sim_data"))
DATASET_VERSION = 1


def bmode_renderer_digest() -> str:
    """Digest of the B-mode renderer's code and PSF table: cached B-mode renders are
    re-made when the images they hold would differ."""
    import hashlib

    sensors = Path(__file__).resolve().parents[1] / "sensors"
    h = hashlib.sha256()
    for name in ("ultrasound.py", "_bmode_kernel.py", "psf.py", "data/bmode_psf_simus.json"):
        h.update((sensors / name).read_bytes())
    return h.hexdigest()[:16]


class ArmDataset(NamedTuple):
    inputs: np.ndarray  # (N, h, w, 3) uint8
    targets: np.ndarray  # (N, 2, h, w) uint8, coverage of arm / robot × 255
    labels_packed: np.ndarray  # (N, 2, H, ceil(W/8)) uint8, np.packbits of the full-res masks
    full_size: tuple[int, int]  # (W, H)

    def labels(self, i: int) -> np.ndarray:
        """(2, H, W) bool full-resolution masks (arm, robot) of sample i."""
        W = self.full_size[0]
        return np.unpackbits(self.labels_packed[i], axis=-1, count=W).astype(bool)


class FrameDataset(NamedTuple):
    """Frames at the camera's resolution (for nets that crop or zoom themselves)."""

    rgb: np.ndarray  # (N, H, W, 3) uint8, with sensor noise
    labels_packed: np.ndarray  # (N, 3, H, ceil(W/8)) uint8, np.packbits of target, robot, all skin
    full_size: tuple[int, int]  # (W, H)

    def labels(self, i: int) -> np.ndarray:
        """(3, H, W) bool masks (the variant's target, robot, all visible skin) of sample i."""
        return np.unpackbits(self.labels_packed[i], axis=-1, count=self.full_size[0]).astype(bool)


class BModeDataset(NamedTuple):
    images: np.ndarray  # (N, 550, 375) uint8
    masks: np.ndarray  # (N, 550, 375) bool
    sweep: np.ndarray  # (N,) int, the sweep each frame belongs to


def _write_atomic_dir(final: Path, arrays: dict[str, np.ndarray], meta: dict) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=final.name + ".tmp"))
    try:
        for name, arr in arrays.items():
            np.save(tmp / f"{name}.npy", arr)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _cached(folder: Path, meta: dict) -> bool:
    try:
        return json.loads((folder / "meta.json").read_text()) == meta
    except (OSError, ValueError):
        return False


def soft_target(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Fraction of each input pixel covered by `mask` (area resize), as uint8 0–255."""
    cov = cv2.resize(mask.astype(np.float32), tuple(size), interpolation=cv2.INTER_AREA)
    return np.round(cov * 255.0).astype(np.uint8)


def render_arm_dataset(variant: str, n: int, seed: int, input_size: tuple[int, int] = (256, 192),
                       cache: Path = DEFAULT_CACHE, progress: bool = True, yaw_range_deg: float = 60.0) -> ArmDataset:
    """n domain-randomised frames of `variant` from seed `seed` (cached)."""
    from russ_sim.perception.segmenter import to_network_input
    from russ_sim.training.arm_scenes import ArmSceneConfig, ArmSceneRenderer

    cfg = ArmSceneConfig(variant=variant, yaw_range_deg=yaw_range_deg)
    meta = {"version": DATASET_VERSION, "kind": "arm", "variant": variant, "n": int(n), "seed": int(seed),
            "input_size": list(input_size), "full_size": [cfg.width, cfg.height], "scene": cfg.__dict__}
    yaw_tag = "" if yaw_range_deg == 60.0 else f"_yaw{yaw_range_deg:g}"
    folder = Path(cache) / f"{variant}_n{n}_seed{seed}_{input_size[0]}x{input_size[1]}{yaw_tag}"
    if not _cached(folder, meta):
        w, h = input_size
        inputs = np.empty((n, h, w, 3), dtype=np.uint8)
        targets = np.empty((n, 2, h, w), dtype=np.uint8)
        packed = np.empty((n, 2, cfg.height, (cfg.width + 7) // 8), dtype=np.uint8)
        renderer = ArmSceneRenderer(cfg)
        rng = np.random.default_rng(seed)
        try:
            for i in tqdm(range(n), desc=f"render {variant} (seed {seed})", disable=not progress, unit="img"):
                f = renderer.sample(rng)
                inputs[i] = to_network_input(f.rgb, input_size)
                targets[i, 0] = soft_target(f.arm, input_size)
                targets[i, 1] = soft_target(f.robot, input_size)
                packed[i] = np.packbits(np.stack([f.arm, f.robot]), axis=-1)
        finally:
            renderer.close()
        _write_atomic_dir(folder, {"inputs": inputs, "targets": targets, "labels": packed}, meta)
    return ArmDataset(np.load(folder / "inputs.npy"), np.load(folder / "targets.npy"),
                      np.load(folder / "labels.npy"), tuple(meta["full_size"]))


def render_frame_dataset(variant: str, n: int, seed: int, cache: Path = DEFAULT_CACHE,
                         progress: bool = True) -> FrameDataset:
    """n domain-randomised frames of `variant` from seed `seed` at the camera's resolution
    (cached). Same frames as `render_arm_dataset` with the same seed."""
    from russ_sim.training.arm_scenes import ArmSceneConfig, ArmSceneRenderer

    cfg = ArmSceneConfig(variant=variant)
    meta = {"version": DATASET_VERSION, "kind": "arm_frames", "variant": variant, "n": int(n), "seed": int(seed),
            "full_size": [cfg.width, cfg.height], "scene": cfg.__dict__}
    folder = Path(cache) / f"{variant}_frames_n{n}_seed{seed}"
    if not _cached(folder, meta):
        rgb = np.empty((n, cfg.height, cfg.width, 3), dtype=np.uint8)
        packed = np.empty((n, 3, cfg.height, (cfg.width + 7) // 8), dtype=np.uint8)
        renderer = ArmSceneRenderer(cfg)
        rng = np.random.default_rng(seed)
        try:
            for i in tqdm(range(n), desc=f"render {variant} frames (seed {seed})", disable=not progress, unit="img"):
                f = renderer.sample(rng)
                rgb[i] = f.rgb
                packed[i] = np.packbits(np.stack([f.arm, f.robot, f.skin]), axis=-1)
        finally:
            renderer.close()
        _write_atomic_dir(folder, {"rgb": rgb, "labels": packed}, meta)
    return FrameDataset(np.load(folder / "rgb.npy"), np.load(folder / "labels.npy"), tuple(meta["full_size"]))


def render_bmode_dataset(n_sweeps: int, frames_per_sweep: int, seed: int, cache: Path = DEFAULT_CACHE,
                         progress: bool = True, probe_variants: tuple[tuple[int, float], ...] | None = None
                         ) -> BModeDataset:
    """Frames along `n_sweeps` random sweeps over the artery (cached). probe_variants:
    (scatterer seed, dynamic range dB) pairs to draw from (default: the training ones)."""
    from russ_sim.training.bmode_sweeps import PROBE_VARIANTS, BModeSweepRenderer

    probe_variants = tuple(tuple(v) for v in (probe_variants or PROBE_VARIANTS))
    meta = {"version": DATASET_VERSION, "kind": "bmode", "n_sweeps": int(n_sweeps),
            "frames_per_sweep": int(frames_per_sweep), "seed": int(seed),
            "probe_variants": [list(v) for v in probe_variants], "renderer": bmode_renderer_digest()}
    tag = "_".join(f"{s}-{dr:g}" for s, dr in probe_variants)
    folder = Path(cache) / f"bmode_s{n_sweeps}x{frames_per_sweep}_seed{seed}_probes{tag}"
    if not _cached(folder, meta):
        renderer = BModeSweepRenderer(probe_variants)
        rng = np.random.default_rng(seed)
        n = n_sweeps * frames_per_sweep
        images = np.empty((n, renderer.height, renderer.width), dtype=np.uint8)
        masks = np.empty((n, renderer.height, renderer.width), dtype=bool)
        sweep = np.repeat(np.arange(n_sweeps), frames_per_sweep)
        bar = tqdm(total=n, desc=f"render B-mode sweeps (seed {seed})", disable=not progress, unit="img")
        for s in range(n_sweeps):
            for k, frame in enumerate(renderer.sweep(rng, frames_per_sweep)):
                images[s * frames_per_sweep + k] = frame.image
                masks[s * frames_per_sweep + k] = frame.vessel_mask
                bar.update()
        bar.close()
        _write_atomic_dir(folder, {"images": images, "masks": masks, "sweep": sweep}, meta)
    return BModeDataset(np.load(folder / "images.npy"), np.load(folder / "masks.npy"), np.load(folder / "sweep.npy"))
