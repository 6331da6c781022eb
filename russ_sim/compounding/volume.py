"""Tracked frames → a voxel volume (mean of the pixels falling in each voxel), plus the
vessel mask volume; written as NRRD with its geometry."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import nrrd
import numpy as np

from russ_sim.atomic import atomic_path
from russ_sim.compounding.frames import TrackedFrame, frame_points
from russ_sim.sensors.ultrasound import UltrasoundConfig


class Volume(NamedTuple):
    intensity: np.ndarray  # (nx, ny, nz) float32 mean grey level, 0 where no pixel fell
    vessel: np.ndarray  # (nx, ny, nz) uint8 1 where most pixels were vessel
    count: np.ndarray  # (nx, ny, nz) uint16 pixels per voxel
    origin: np.ndarray  # (3,) m, centre of voxel (0, 0, 0) in the volume frame
    spacing: float  # m


def compound(frames: list[TrackedFrame], T_volume_base: list[np.ndarray] | np.ndarray, spacing: float = 0.0005,
             config: UltrasoundConfig = UltrasoundConfig(), margin: float = 0.002) -> Volume:
    """Nearest-voxel compounding of `frames` into the frame `T_volume_base` maps {b} into
    (one 4×4 for all frames, or one per frame: sweeps placed by different transforms)."""
    if not frames:
        raise ValueError("compound() needs at least one tracked frame")
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 m, got {spacing}")
    Ts = [np.asarray(T_volume_base)] * len(frames) if np.ndim(T_volume_base) == 2 else list(T_volume_base)
    if len(Ts) != len(frames):
        raise ValueError(f"got {len(Ts)} transforms for {len(frames)} frames")
    pts = [frame_points(f, config, T).reshape(-1, 3) for f, T in zip(frames, Ts)]
    lo = np.min([p.min(axis=0) for p in pts], axis=0) - margin
    hi = np.max([p.max(axis=0) for p in pts], axis=0) + margin
    shape = np.ceil((hi - lo) / spacing).astype(int) + 1
    if np.prod(shape) > 4e8:
        raise ValueError(f"volume of {shape} voxels at {spacing} m is too large; raise spacing")
    total = np.zeros(int(np.prod(shape)), np.float64)
    vessel = np.zeros(int(np.prod(shape)), np.float64)
    count = np.zeros(int(np.prod(shape)), np.int64)
    for f, p in zip(frames, pts):
        ijk = np.rint((p - lo) / spacing).astype(np.int64)
        flat = np.ravel_multi_index(ijk.T, shape)
        np.add.at(total, flat, f.image.reshape(-1))
        if f.vessel is not None:
            np.add.at(vessel, flat, f.vessel.reshape(-1))
        np.add.at(count, flat, 1)
    hit = count > 0
    mean = np.zeros_like(total)
    mean[hit] = total[hit] / count[hit]
    ves = np.zeros(total.shape, np.uint8)
    ves[hit] = (vessel[hit] / count[hit]) > 0.5
    return Volume(mean.reshape(shape).astype(np.float32), ves.reshape(shape),
                  np.minimum(count, 65535).astype(np.uint16).reshape(shape), lo, spacing)


def write_nrrd(volume: Volume, path: Path) -> tuple[Path, Path]:
    """Intensity to `path`, vessel mask next to it (`*_vessel.nrrd`); atomic writes, mm."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"space": "left-posterior-superior", "space directions": np.eye(3) * volume.spacing * 1e3,
              "space origin": volume.origin * 1e3, "kinds": ["domain"] * 3}
    out = []
    for data, p in ((volume.intensity, path), (volume.vessel, path.with_name(path.stem + "_vessel.nrrd"))):
        with atomic_path(p, ".nrrd.tmp") as tmp:
            nrrd.write(str(tmp), data, header)
        out.append(p)
    return out[0], out[1]
