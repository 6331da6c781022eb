"""The arm's elbow: flexion of the forearm against the upper arm, and rotation of the
forearm about its long axis, with the skin and the artery blended over the elbow.

The phantom's geometry (geometry.py) is the arm at rest: elbow extended, forearm
supinated (the artery on top), lying on the board. An articulation moves each rest point
p of {ph} to

    q = J + R_y(−w·θ) · R_x(w·ψ) · (p − J),    w = smoothstep((p_x − x_e + h) / 2h)

J: the elbow's centre, on the humerus's axis at the elbow station x_e; θ: flexion (the
forearm rises off the board, the artery on the inner side of the bend, as the brachial
artery runs in front of the elbow); ψ: forearm rotation about its long axis (positive
turns the top towards −y); h: the blend's half-width. The upper arm (w = 0) stays, the
forearm (w = 1) moves rigidly, and the tissue over the elbow bends between them, so every
curve of the rest arm — the artery's centreline among them — stays continuous and smooth.

Ranges: the normal active range of the elbow is 0–150° of flexion, and of the forearm
80° of pronation and 80° of supination from neutral (AAOS, *Joint Motion: Method of
Measuring and Recording*, 1965). The twin limits flexion to `FLEXION_MAX_DEG`: past it the
blend's inner side folds onto itself (see `fold_margin`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from russ_sim.phantom.geometry import ArmPhantom

FLEXION_RANGE_DEG = (0.0, 150.0)  # AAOS 1965: normal active elbow flexion
ROTATION_RANGE_DEG = (-80.0, 80.0)  # AAOS 1965: pronation / supination from neutral, 80° each
FLEXION_MAX_DEG = 40.0  # the twin's skin blend stays fold-free up to here (tests/test_articulation.py)
BLEND_HALF_WIDTH = 0.025  # m: the skin bends over ±25 mm about the elbow crease

UPPER_ARM, FOREARM = 0, 1


@dataclass(frozen=True)
class Articulation:
    """Elbow flexion and forearm rotation (degrees) from the rest pose."""

    flexion_deg: float = 0.0
    rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = FLEXION_RANGE_DEG
        f = self.flexion_deg
        if not (np.isfinite(f) and lo <= f <= min(hi, FLEXION_MAX_DEG)):
            raise ValueError(f"flexion_deg must be in [{lo:g}, {FLEXION_MAX_DEG:g}] (the elbow's range "
                             f"{lo:g}–{hi:g}°, limited to where the twin's skin blend stays fold-free), got {f!r}")
        lo, hi = ROTATION_RANGE_DEG
        r = self.rotation_deg
        if not (np.isfinite(r) and lo <= r <= hi):
            raise ValueError(f"rotation_deg must be in [{lo:g}, {hi:g}] (pronation / supination), got {r!r}")

    @property
    def is_rest(self) -> bool:
        return self.flexion_deg == 0.0 and self.rotation_deg == 0.0


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Elbow:
    """The elbow of a phantom: its centre J and the blend's half-width h."""

    phantom: ArmPhantom
    half_width: float = BLEND_HALF_WIDTH

    @property
    def station(self) -> float:
        return float(self.phantom.params.elbow_x)

    @property
    def centre(self) -> np.ndarray:
        """J: on the humerus's axis at the elbow station (the joint's flexion axis is y)."""
        x = np.array([self.station])
        humerus = self.phantom.bones(x)[0]
        return np.array([self.station, float(humerus[1][0]), float(humerus[2][0])])

    def weight(self, x_rest: np.ndarray) -> np.ndarray:
        """w(x): 0 on the upper arm, 1 on the forearm, smooth over the blend."""
        return smoothstep((np.asarray(x_rest, dtype=float) - self.station + self.half_width) / (2 * self.half_width))

    def rotation(self, art: Articulation, w: np.ndarray | float = 1.0) -> np.ndarray:
        """R(w) = R_y(−w·θ)·R_x(w·ψ): (..., 3, 3) for weights w."""
        w = np.asarray(w, dtype=float)
        th, ps = np.radians(art.flexion_deg), np.radians(art.rotation_deg)
        return _rot_y(-w * th) @ _rot_x(w * ps)

    def forearm_transform(self, art: Articulation) -> np.ndarray:
        """4×4: the forearm's rest frame → its articulated pose, in {ph}."""
        R, J = self.rotation(art), self.centre
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, J - R @ J
        return T

    def articulate(self, p_rest: np.ndarray, art: Articulation) -> np.ndarray:
        """Rest points (N, 3) of {ph} → their articulated positions (N, 3)."""
        p = np.asarray(p_rest, dtype=float)
        if art.is_rest:
            return p.copy()
        J = self.centre
        R = self.rotation(art, self.weight(p[..., 0])) - np.eye(3)  # q = p + (R − I)(p − J): exact where R = I
        return p + np.einsum("...ij,...j->...i", R, p - J)

    def rest(self, q: np.ndarray, art: Articulation, iterations: int = 60) -> np.ndarray:
        """Articulated points (N, 3) → their rest positions: the inverse of `articulate`.
        Each point's weight w solves smoothstep(x(w)) = w, x(w) the rest station of
        R(w)ᵀ(q − J); the root is unique where the blend does not fold, and bisection
        finds it to 2⁻⁶⁰."""
        q = np.asarray(q, dtype=float)
        if art.is_rest:
            return q.copy()
        J = self.centre
        d = q - J
        lo = np.zeros(q.shape[:-1])
        hi = np.ones(q.shape[:-1])
        for _ in range(iterations):  # g(w) = w(x(w)) − w: g(0) ≥ 0, g(1) ≤ 0
            mid = 0.5 * (lo + hi)
            x = J[0] + np.einsum("...ji,...j->...i", self.rotation(art, mid), d)[..., 0]
            up = self.weight(x) > mid
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        w = 0.5 * (lo + hi)
        return q + np.einsum("...ji,...j->...i", self.rotation(art, w) - np.eye(3), d)

    def part(self, p_rest: np.ndarray) -> np.ndarray:
        """Which part each rest point belongs to: UPPER_ARM (x < x_e) or FOREARM."""
        return np.where(np.asarray(p_rest, dtype=float)[..., 0] < self.station, UPPER_ARM, FOREARM)

    def fold_margin(self, p_rest: np.ndarray, art: Articulation, step: float = 1e-5) -> np.ndarray:
        """det ∂q/∂p at rest points (central differences): > 0 where the articulated tissue
        keeps its orientation, ≤ 0 where it folds. The inner side of the bend shortens
        by ~(height above J)·θ·w′(x), and w′ peaks at 1.5 / 2h."""
        p = np.asarray(p_rest, dtype=float)
        cols = []
        for k in range(3):
            e = np.zeros(3)
            e[k] = step
            cols.append((self.articulate(p + e, art) - self.articulate(p - e, art)) / (2 * step))
        return np.linalg.det(np.stack(cols, axis=-1))

    def artery_centerline(self, x_rest: np.ndarray, art: Articulation) -> np.ndarray:
        """The artery's centreline (N, 3) at rest stations x, articulated."""
        return self.articulate(self.phantom.artery_centerline(np.asarray(x_rest, dtype=float)), art)


def part_volume(labels: np.ndarray, origin: np.ndarray, spacing: float, station: float,
                tissue: tuple[int, ...] = (1, 2, 3, 4, 5, 6)) -> np.ndarray:
    """The "CT" label volume split into the parts: int8 per voxel, UPPER_ARM or FOREARM for
    the arm's tissues (skin to blood) by the voxel's rest station against the elbow's, −1
    for air and the board. The B-mode reads the one rest volume through the bend (a
    pixel's rest point); this is the volume each part's rigid share of it comes from."""
    x = origin[0] + spacing * np.arange(labels.shape[0])
    out = np.where(np.isin(labels, tissue), np.int8(UPPER_ARM), np.int8(-1)).astype(np.int8)
    out[(x >= station)[:, None, None] & (out >= 0)] = FOREARM
    return out
