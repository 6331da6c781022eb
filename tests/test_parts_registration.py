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


@pytest.mark.parametrize("flexion, rotation", [(25.0, 0.0), (20.0, 20.0)])
def test_the_twins_camera_cloud_is_split_into_its_true_parts(flexion, rotation):
    """The bent arm in the scene seen by the Kinect (its depth, the arm's true pixels),
    registered part-wise with the elbow the CT's bones give: ≥ 95 % of the labelled points
    on the part they truly belong to (each taken back to the rest arm by the true bend)."""
    import mujoco

    from russ_sim.registration import camera_cloud
    from russ_sim.registration.parts import ct_elbow
    from russ_sim.scene import SceneConfig, build_model, park_robot, reset_to_home
    from russ_sim.scene.articulated import forearm_mocap_pose
    from russ_sim.scene.render import RGBDRenderer
    from russ_sim.sensors.camera import camera_pose, intrinsics

    m = build_model(SceneConfig(articulated=True))
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    park_robot(m, d)
    art = Articulation(flexion, rotation)
    d.mocap_pos[1], d.mocap_quat[1] = forearm_mocap_pose(d.mocap_pos[0], d.mocap_quat[0], ELBOW.forearm_transform(art))
    mujoco.mj_forward(m, d)
    renderer = RGBDRenderer(m, 384, 512)
    try:
        _, depth = renderer.render(d, "kinect")
        seg = renderer.render_segmentation(d, "kinect")
    finally:
        renderer.close()
    T_cam = camera_pose(m, d)
    cloud = camera_cloud(depth, intrinsics(m, "kinect", 512, 384), seg == m.geom("skin").id, T_cam)
    bid = m.body("phantom").id
    T_ph = np.eye(4)
    T_ph[:3, :3], T_ph[:3, 3] = d.xmat[bid].reshape(3, 3), d.xpos[bid]
    in_ph = (cloud.points - T_ph[:3, 3]) @ T_ph[:3, :3]
    truth = ELBOW.part(ELBOW.rest(in_ph, art))
    station, centre = ct_elbow()
    joint = np.eye(4)
    joint[:3, 3] = centre
    tmpl = skin_template()
    init = T_ph.copy()
    init[:3, 3] += [0.003, -0.002, 0.0]  # the board did not move; the last registration was off by a few mm
    res = register_parts(tmpl.points, np.where(tmpl.points[:, 0] < station, UPPER_ARM, FOREARM), joint,
                         cloud.points, init, viewpoint=cloud.viewpoint)
    assert res.success, res.reason
    labelled = res.labels >= 0
    assert labelled.mean() > 0.95
    right = np.mean(res.labels[labelled] == truth[labelled])
    assert right >= 0.95, right
    assert res.flexion_deg == pytest.approx(flexion, abs=1.5) and res.rotation_deg == pytest.approx(rotation, abs=3.0)


def test_the_elbow_is_found_in_the_cts_bones():
    """From the CT's bone voxels alone: the station within a voxel of the generator's
    elbow, the centre within 1 mm of the humerus's axis there (Elbow.centre)."""
    from russ_sim.registration.parts import ct_elbow

    station, centre = ct_elbow()
    assert abs(station - PH.params.elbow_x) <= 0.0005
    assert np.linalg.norm(centre - ELBOW.centre) < 0.001


def test_arm_pose_is_each_part_rigid_and_smooth_between():
    from russ_sim.registration.parts import ArmPose

    T_up = _board_move(5)
    T_fore = T_up @ ELBOW.forearm_transform(Articulation(20.0, 15.0))
    T_fore[:3, 3] += [0.001, -0.0005, 0.0007]  # a forearm estimate not exactly about the joint
    arm = ArmPose(T_up, T_fore, PH.params.elbow_x, ELBOW.centre, 0.025)
    xs = np.linspace(-0.2, 0.2, 801)
    line = PH.artery_centerline(xs)
    q = arm.points(line)
    up, fore = xs < -0.025, xs > 0.025
    assert np.allclose(q[up], line[up] @ T_up[:3, :3].T + T_up[:3, 3], atol=1e-12)
    assert np.allclose(q[fore], line[fore] @ T_fore[:3, :3].T + T_fore[:3, 3], atol=1e-12)
    steps = np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert steps.max() < 2.0 * np.linalg.norm(np.diff(line, axis=0), axis=1).max()  # no jump over the blend
    # poses there and back
    T = np.tile(np.eye(4), (len(xs), 1, 1))
    T[:, :3, 3] = line
    T[:, :3, :3] = Rotation.from_euler("x", np.linspace(-0.3, 0.3, len(xs))[:, None]).as_matrix()
    back = arm.rest_poses(arm.poses(T))
    assert np.abs(back - T).max() < 1e-9
    rigid = ArmPose.rigid(T_up, 0.0, ELBOW.centre)
    assert np.allclose(rigid.poses(T), T_up @ T, atol=1e-12)
