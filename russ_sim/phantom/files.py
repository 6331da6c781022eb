"""Read the generated phantom files: the "CT" label volume and the mesh paths."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from russ_sim import paths


class LabelVolume(NamedTuple):
    """Segmented "CT" of the phantom, in the phantom frame {ph} (metres)."""

    labels: np.ndarray  # (Nx, Ny, Nz) uint8, values in russ_sim.phantom.LABELS
    spacing: float  # m, isotropic voxel size
    origin: np.ndarray  # (3,) m, centre of voxel (0, 0, 0)

    def index_of(self, points: np.ndarray) -> np.ndarray:
        """Nearest voxel indices (N, 3) of points (N, 3) in {ph}; may fall outside the grid."""
        return np.rint((np.asarray(points) - self.origin) / self.spacing).astype(int)

    def label_at(self, points: np.ndarray) -> np.ndarray:
        """Label of the voxel nearest to each point; 0 (air) outside the volume."""
        idx = self.index_of(points)
        shape = np.array(self.labels.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(idx), dtype=np.uint8)
        out[inside] = self.labels[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
        return out


def phantom_meta() -> dict:
    """Generator parameters and constants written beside the files (phantom.json)."""
    return json.loads(paths.require(paths.PHANTOM_DIR / "phantom.json").read_text())


@lru_cache(maxsize=2)
def load_ct(path: Path | None = None) -> LabelVolume:
    """The label volume from arm_ct.nrrd (cached; treat the array as read-only)."""
    import nrrd  # pynrrd

    path = paths.require(path or paths.PHANTOM_DIR / "arm_ct.nrrd")
    labels, header = nrrd.read(str(path))
    directions = np.asarray(header["space directions"], dtype=float)
    spacing_mm = np.diag(directions)
    if not np.allclose(directions, np.diag(spacing_mm)) or not np.allclose(spacing_mm, spacing_mm[0]):
        raise ValueError(f"{path}: expected an axis-aligned isotropic volume, got space directions {directions.tolist()}")
    labels.setflags(write=False)
    return LabelVolume(labels, float(spacing_mm[0]) / 1000.0, np.asarray(header["space origin"], float) / 1000.0)


def skin_mesh_path() -> Path:
    return paths.require(paths.PHANTOM_DIR / "arm_skin.stl")


def artery_mesh_path() -> Path:
    return paths.require(paths.PHANTOM_DIR / "arm_artery.stl")
