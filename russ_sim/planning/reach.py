"""Which probe poses the iiwa14 can hold: the elbow (joint 4) angle a pose needs.

The wrist centre sits (flange-to-wrist + flange-to-probe) behind the probe along its
axis; its distance d from the shoulder fixes |q4| through the two link lengths alone
(law of cosines), whatever the redundant joints do. Probe poses close to the base at
table height need more than the ±120° joint 4 allows — after a large phantom move part
of the path can lie there, and the controller's limit spring then drags the probe off
its path. The planner trims such stretches rather than scan them.
"""

from __future__ import annotations

import numpy as np

# LBR iiwa 14 R820, modified DH (docs/twin.md; MuJoCo Menagerie kuka_iiwa_14 and Drake): shoulder height d1, upper arm d3,
# forearm d5, wrist-to-flange d7; probe holder T^f_p along the flange z
# (assets/iiwa14/probe_holder.xml); joint 4 range (assets/iiwa14/iiwa14.xml).
SHOULDER = np.array([0.0, 0.0, 0.36])
UPPER_ARM = 0.42
FOREARM = 0.40
WRIST_TO_PROBE = 0.126 + 0.145
JOINT4_LIMIT = 2.0944
# the controller's limit spring acts within 0.09 rad of the limit (ImpedanceGains); keep clear of it
ELBOW_MARGIN = 0.09 + 0.015
STRETCH_MARGIN = 0.15  # rad: keep the elbow this far from straight (the shoulder–wrist singularity)


def elbow_angle(positions: np.ndarray, z_axes: np.ndarray) -> np.ndarray:
    """|q4| (rad) the iiwa14 needs to put the probe at `positions` (N, 3) in {b} with its
    axis along `z_axes` (N, 3); NaN where the wrist is out of reach."""
    p = np.atleast_2d(np.asarray(positions, float))
    z = np.atleast_2d(np.asarray(z_axes, float))
    d = np.linalg.norm(p - WRIST_TO_PROBE * z - SHOULDER, axis=1)
    c = (d ** 2 - UPPER_ARM ** 2 - FOREARM ** 2) / (2 * UPPER_ARM * FOREARM)
    out = np.full(len(d), np.nan)
    ok = np.abs(c) <= 1.0
    out[ok] = np.arccos(c[ok])
    return out


def reachable(positions: np.ndarray, z_axes: np.ndarray) -> np.ndarray:
    """Poses the robot holds with joint 4 outside its limit margin and away from a straight arm."""
    q4 = elbow_angle(positions, z_axes)
    return np.isfinite(q4) & (q4 <= JOINT4_LIMIT - ELBOW_MARGIN) & (q4 >= STRETCH_MARGIN)
