"""Random moves of the phantom during an episode: of the board, and of the elbow.

Paper Sec. IV: the phantom with its table is moved by hand within a 110 × 140 mm
rectangle and up to 80° about the vertical. Here each rigid move is a planar motion
(x, y, yaw in {b}) with a minimum-jerk time profile over 1–2 s, drawn from the env's
seeded generator; the env applies it kinematically (mocap) at every physics step.

Beyond the paper, a move may bend the arm (`move_kind`): the elbow flexes and the
forearm turns about its long axis (russ_sim.phantom.articulation) to angles drawn in
`move_flexion_deg` and `move_forearm_rotation_deg` (the rotation's sign at random),
with the same time profile; "combined" bends the arm and moves the board at once.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from russ_sim.config import TaskConfig
from russ_sim.phantom.articulation import Articulation


class PlanarPose(NamedTuple):
    x: float  # m, {b}
    y: float
    yaw: float  # rad about z_b


class PhantomMove(NamedTuple):
    start_s: float
    duration_s: float
    before: PlanarPose
    after: PlanarPose
    bend_before: Articulation = Articulation()
    bend_after: Articulation = Articulation()

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


def minimum_jerk(u: float) -> float:
    """s(u) = 10u³ − 15u⁴ + 6u⁵ on [0, 1]: zero velocity and acceleration at both ends."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def sample_moves(rng: np.random.Generator, config: TaskConfig, start: PlanarPose) -> list[PhantomMove]:
    """`config.moves` moves with start times in `move_window_s`, at least `move_min_gap_s`
    apart; each target pose is drawn in the rectangle around the *initial* pose, each
    target bend (kinds other than rigid) from rest. A rigid move draws exactly what it
    drew before bends existed: its episodes are unchanged."""
    moves: list[PhantomMove] = []
    lo, hi = config.move_window_s
    t = lo
    pose = start
    bend = Articulation()
    tx, ty = config.move_translation_m
    max_yaw = np.radians(config.move_rotation_deg)
    for k in range(config.moves):
        remaining = config.moves - k - 1
        latest = max(t, hi - remaining * config.move_min_gap_s)
        t_start = float(rng.uniform(t, latest)) if latest > t else t
        duration = float(rng.uniform(*config.move_duration_s))
        kind = config.move_kind
        if kind in ("rigid", "combined"):
            after = PlanarPose(
                start.x + float(rng.uniform(-tx / 2, tx / 2)),
                start.y + float(rng.uniform(-ty / 2, ty / 2)),
                start.yaw + float(rng.uniform(-max_yaw, max_yaw)),
            )
        else:
            after = pose
        flexion = float(rng.uniform(*config.move_flexion_deg)) if kind in ("flexion", "combined") else 0.0
        rotation = 0.0
        if kind in ("rotation", "combined"):
            rotation = float(rng.uniform(*config.move_forearm_rotation_deg)) * (1.0 if rng.random() < 0.5 else -1.0)
        bend_after = Articulation(flexion, rotation)
        moves.append(PhantomMove(t_start, duration, pose, after, bend, bend_after))
        pose, bend = after, bend_after
        t = t_start + max(config.move_min_gap_s, duration)
    return moves


def _progress(moves: list[PhantomMove], t: float) -> tuple[PhantomMove | None, float | None]:
    """The last move begun by sim time t and its minimum-jerk progress s then (None once
    it has ended); (None, None) before the first."""
    last = None
    for mv in moves:
        if t < mv.start_s:
            break
        if t < mv.end_s:
            return mv, minimum_jerk((t - mv.start_s) / mv.duration_s)
        last = mv
    return last, None


def pose_at(moves: list[PhantomMove], initial: PlanarPose, t: float) -> tuple[PlanarPose, bool]:
    """Phantom pose at sim time t, and whether it is moving then."""
    mv, s = _progress(moves, t)
    if mv is None:
        return initial, False
    if s is None:
        return mv.after, False
    b, a = mv.before, mv.after
    return PlanarPose(b.x + s * (a.x - b.x), b.y + s * (a.y - b.y), b.yaw + s * (a.yaw - b.yaw)), True


def bend_at(moves: list[PhantomMove], t: float) -> Articulation:
    """The arm's articulation at sim time t (rest before the first move)."""
    mv, s = _progress(moves, t)
    if mv is None:
        return Articulation()
    if s is None:
        return mv.bend_after
    b, a = mv.bend_before, mv.bend_after
    return Articulation(b.flexion_deg + s * (a.flexion_deg - b.flexion_deg),
                        b.rotation_deg + s * (a.rotation_deg - b.rotation_deg))
