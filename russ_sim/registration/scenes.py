"""Scene variants the registration layer needs, built from the default spec (never saved).

* `chessboard_spec`: the hand–eye calibration set-up of the paper — a chessboard lying on
  the table — added to the composed scene. The board is geometry, not a texture: a white
  plate with black square tiles, so every corner's position in {b} follows from the
  numbers here and nothing depends on how a renderer maps textures onto boxes. It does
  not collide (the probe tip touches its surface without being pushed off).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from russ_sim.scene.compose import SceneConfig, _quiet_empty_prefix, build_spec


@dataclass(frozen=True)
class Chessboard:
    """A chessboard lying flat on the table. Lengths in metres, base frame.

    inner: inner corners (columns along +x_b, rows along +y_b) — OpenCV's pattern size.
    The square at the board's (−x, −y) corner is black; rows/cols are odd × even so the
    pattern has no 180° symmetry.
    """

    inner: tuple[int, int] = (7, 6)
    square: float = 0.04
    center: tuple[float, float] = (0.62, 0.0)
    thickness: float = 0.003
    border: float = 0.03

    def __post_init__(self) -> None:
        c, r = self.inner
        if c < 3 or r < 3 or (c + r) % 2 == 0:
            raise ValueError(f"inner corners must be >= 3 each and one odd, one even (no 180° symmetry), got {self.inner}")
        if not self.square > 0:
            raise ValueError(f"square must be > 0 m, got {self.square}")

    @property
    def top(self) -> float:
        return self.thickness

    def corners_base(self) -> np.ndarray:
        """(cols·rows, 3) inner-corner positions in {b}, row-major from the (−x, −y) corner."""
        c, r = self.inner
        xs = (np.arange(c) - (c - 1) / 2) * self.square + self.center[0]
        ys = (np.arange(r) - (r - 1) / 2) * self.square + self.center[1]
        X, Y = np.meshgrid(xs, ys)  # rows along y, columns along x
        return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, self.top)])


def chessboard_spec(board: Chessboard = Chessboard(), config: SceneConfig = SceneConfig(with_phantom=False)) -> mujoco.MjSpec:
    """The composed scene with `board` on the table (calibration only; contract names untouched)."""
    spec = build_spec(config)
    world = spec.worldbody
    c, r = board.inner
    nx, ny = c + 1, r + 1  # squares
    half = np.array([nx * board.square / 2 + board.border, ny * board.square / 2 + board.border])
    plate = world.add_geom()
    plate.name = "calib_board"
    plate.type = mujoco.mjtGeom.mjGEOM_BOX
    plate.size = [half[0], half[1], board.thickness / 2 - 1e-4]
    plate.pos = [board.center[0], board.center[1], board.thickness / 2 - 1e-4]
    plate.rgba = [0.97, 0.97, 0.97, 1.0]
    plate.contype = plate.conaffinity = 0
    plate.group = 1
    for i in range(nx):
        for j in range(ny):
            if (i + j) % 2:
                continue  # (0, 0) at (−x, −y) is black
            tile = world.add_geom()
            tile.name = f"calib_square_{i}_{j}"
            tile.type = mujoco.mjtGeom.mjGEOM_BOX
            tile.size = [board.square / 2, board.square / 2, 1e-4]
            tile.pos = [board.center[0] + (i - nx / 2 + 0.5) * board.square,
                        board.center[1] + (j - ny / 2 + 0.5) * board.square, board.thickness - 1e-4]
            tile.rgba = [0.05, 0.05, 0.05, 1.0]
            tile.contype = tile.conaffinity = 0
            tile.group = 1
    return spec


def compile_spec(spec: mujoco.MjSpec) -> mujoco.MjModel:
    with _quiet_empty_prefix():
        return spec.compile()
