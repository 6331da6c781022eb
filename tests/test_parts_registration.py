"""Part-wise registration (russ_sim.registration.parts) on an arm articulated by known
truth: the skin seen from above, resampled, articulated at the elbow, moved rigidly and
noised; the parts, their poses and the joint's angles are known."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.articulation import Articulation, Elbow
from russ_sim.registration import skin_template
from russ_sim.registration.parts import FOREARM, UPPER_ARM, PartsConfig, _about_joint, joint_angles, register_parts

PH = ArmPhantom()
ELBOW = Elbow(PH)
JOINT = np.eye(4)
JOINT[:3, 3] = ELBOW.centre


def _board_move(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", rng.uniform(-40, 40), degrees=True).as_matrix()
    T[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0]
    return T


def _observed(art: Articulation, T_board: np.ndarray, seed: int):
    """The top of the skin (what a camera above sees), another sample than the template's,
    articulated, moved and noised (0.5 mm); with each point's true part."""
    cloud = skin_template(8000, seed=seed + 1)
    top = cloud.normals[:, 2] > 0.3
    rest = cloud.points[top]
    q = ELBOW.articulate(rest, art)
    q = q @ T_board[:3, :3].T + T_board[:3, 3]
    q += np.random.default_rng(seed).normal(0.0, 0.0005, q.shape)
    return q, ELBOW.part(rest)


def _error(T_est: np.ndarray, T_true: np.ndarray, pts: np.ndarray) -> float:
    """Max distance (m) between the points placed by the two transforms."""
    a = pts @ T_est[:3, :3].T + T_est[:3, 3]
    b = pts @ T_true[:3, :3].T + T_true[:3, 3]
    return float(np.linalg.norm(a - b, axis=1).max())


@pytest.mark.parametrize("flexion, rotation, seed, init_on", [
    (30.0, 0.0, 0, "upper"), (20.0, 25.0, 1, "upper"), (30.0, -20.0, 2, "forearm"),
])
def test_parts_are_split_and_registered_and_the_joint_angles_recovered(flexion, rotation, seed, init_on):
    art = Articulation(flexion, rotation)
    T_board = _board_move(seed)
    target, true_parts = _observed(art, T_board, seed)
    tmpl = skin_template(8000)
    T_fore = T_board @ ELBOW.forearm_transform(art)
    # the whole arm's registration after the move fits one part: the board's move, or the
    # forearm's (either part may then fit better from it and become the anchor)
    init = (T_board if init_on == "upper" else T_fore).copy()
    init[:3, 3] += [0.002, -0.001, 0.001]  # and is off by a few mm
    res = register_parts(tmpl.points, ELBOW.part(tmpl.points), JOINT, target, init)
    assert res.success, res.reason
    labelled = res.labels >= 0
    assert labelled.mean() > 0.97
    right = np.mean(res.labels == true_parts)
    assert right >= 0.95, right
    upper = tmpl.points[(ELBOW.part(tmpl.points) == UPPER_ARM) & (tmpl.points[:, 0] < -0.03)]
    fore = tmpl.points[(ELBOW.part(tmpl.points) == FOREARM) & (tmpl.points[:, 0] > 0.03)]
    assert _error(res.T[UPPER_ARM], T_board, upper) < 0.002
    assert _error(res.T[FOREARM], T_fore, fore) < 0.002
    assert res.flexion_deg == pytest.approx(flexion, abs=1.0) and res.rotation_deg == pytest.approx(rotation, abs=2.0)
    assert np.isfinite(res.rmse).all() and (res.rmse < 0.001).all()  # 0.5 mm noise: the residual of the returned poses


def test_joint_angles_invert_the_joints_rotation():
    art = Articulation(25.0, -35.0)
    T_up = _board_move(4)
    assert joint_angles(T_up, T_up @ ELBOW.forearm_transform(art), JOINT) == pytest.approx((25.0, -35.0))
    # in a joint frame with rotated axes too
    joint = np.eye(4)
    joint[:3, :3] = Rotation.from_euler("zyx", [30.0, -20.0, 10.0], degrees=True).as_matrix()
    joint[:3, 3] = [0.01, -0.02, 0.03]
    for th, ps in ((25.0, -35.0), (-40.0, 70.0), (5.0, 0.0)):
        assert joint_angles(T_up, T_up @ _about_joint(joint, th, ps), joint) == pytest.approx((th, ps))
        # the joint's centre stays where it is
        moved = _about_joint(joint, th, ps) @ np.append(joint[:3, 3], 1.0)
        assert moved[:3] == pytest.approx(joint[:3, 3])


def test_bad_parts_input_names_what_is_valid():
    tmpl = skin_template(8000)
    with pytest.raises(ValueError, match="template_parts must be"):
        register_parts(tmpl.points, np.full(len(tmpl.points), 2), JOINT, tmpl.points, np.eye(4))
    with pytest.raises(ValueError, match="init must be a finite 4x4"):
        register_parts(tmpl.points, ELBOW.part(tmpl.points), JOINT, tmpl.points, np.eye(3))
    with pytest.raises(ValueError, match="reach must be > 0"):
        PartsConfig(reach=0.0)
