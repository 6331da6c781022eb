"""Registration against ground truth: known transforms, rendered frames of the twin,
hand–eye against the true camera pose, re-registration over seeded moves, ArUco e_mc."""

import numpy as np
import pytest
from russ_sim.experiments import rig as rx
from scipy.spatial.transform import Rotation

from russ_sim.registration import (
    PAPER_CROPS,
    CameraCloud,
    Chessboard,
    calibrate_in_twin,
    camera_cloud,
    crop_principal,
    detect_marker,
    e_mc,
    register_clouds,
    register_ct,
    reregister,
    should_resume,
    skin_template,
)
from russ_sim.registration.ct import crop_config
from russ_sim.registration.handeye import detect_corners, park_robot
from russ_sim.sensors.camera import CameraConfig, RGBDCamera
from russ_sim.transforms import apply, invert, make_transform


@pytest.fixture(scope="module")
def handeye():
    return calibrate_in_twin(seed=3)


@pytest.fixture(scope="module")
def rig(handeye):
    r = rx.Rig(handeye[0].T_base_camera, seed=5)
    yield r
    r.close()


@pytest.fixture(scope="module")
def ct_home(rig):
    rig.place()
    return register_ct(rig.cloud())


def _visible_part(points, normals, view):
    return points[normals @ view > 0.2]


def test_register_clouds_recovers_a_known_transform():
    """A partial view (another Poisson sampling) moved by a known transform comes back."""
    a = skin_template(n_points=4000, seed=1)
    view = np.array([0.5, 0.0, 0.85])
    source = _visible_part(a.points, a.normals, view / np.linalg.norm(view))
    b = skin_template(n_points=4000, seed=2).points
    T_true = make_transform(Rotation.from_euler("zx", [65.0, 4.0], degrees=True).as_matrix(), np.array([0.05, -0.03, 0.01]))
    rng = np.random.default_rng(0)
    target = apply(T_true, b) + rng.normal(0, 0.0003, b.shape)
    r = register_clouds(source, target)
    assert r.success, r.reason
    err = np.linalg.norm(apply(r.T_target_source, source) - apply(T_true, source), axis=1)
    assert err.max() < 1e-3
    assert rx.rotation_deg(invert(T_true) @ r.T_target_source) < 0.5
    assert r.rmse < 1e-3 and r.fitness > 0.7  # 4.5 mm sample spacing vs a 3 mm inlier distance
    # ICP alone from a close start converges to the same answer.
    near = make_transform(Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), np.array([0.004, 0.0, 0.0])) @ T_true
    r2 = register_clouds(source, target, global_init=False, init=near)
    assert r2.success and np.linalg.norm(apply(r2.T_target_source, source) - apply(T_true, source), axis=1).max() < 1e-3


def test_register_clouds_bad_input_fails_clearly():
    r = register_clouds(np.zeros((0, 3)), np.zeros((0, 3)))
    assert not r.success and "0 points" in r.reason
    r = register_clouds(np.random.default_rng(0).normal(size=(10, 3)), np.random.default_rng(1).normal(size=(500, 3)))
    assert not r.success and "10 points" in r.reason
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        register_clouds(np.zeros((50, 2)), np.zeros((50, 3)))
    with pytest.raises(ValueError, match="NaN"):
        register_clouds(np.full((50, 3), np.nan), np.zeros((50, 3)))
    with pytest.raises(ValueError, match="4x4"):
        register_clouds(np.zeros((50, 3)), np.zeros((50, 3)), global_init=False, init=np.eye(3))


def test_camera_cloud_keeps_only_the_arm(rig):
    """Table, board, marker and robot are gone: the cloud lies on the true skin, also
    when the mask is dilated (the bounding box only grows) or eroded."""
    import cv2
    from scipy.spatial import cKDTree

    rig.place()
    T_ph_base = invert(rig.T_base_phantom())
    skin = cKDTree(skin_template().points)
    kernel = np.ones((7, 7), np.uint8)
    for change in (None, lambda m: cv2.dilate(m.astype(np.uint8), kernel) > 0, lambda m: cv2.erode(m.astype(np.uint8), kernel) > 0):
        cloud = rig.cloud(change)
        d, _ = skin.query(apply(T_ph_base, cloud.points))
        assert len(cloud.points) > 500
        assert np.mean(d < 0.005) > 0.99, np.percentile(d, [50, 99, 100])
    assert abs(cloud.plane[3] + 0.012) < 0.003  # support plane = the board's top, 12 mm above the table


def test_camera_cloud_bad_input(rig):
    frame = rig.camera.capture(rig.data, rig.rng)
    with pytest.raises(ValueError, match="no pixels"):
        camera_cloud(frame.depth, frame.K, np.zeros(frame.depth.shape, bool), rig.T_base_camera)
    with pytest.raises(ValueError, match="boolean"):
        camera_cloud(frame.depth, frame.K, np.zeros(frame.depth.shape, np.uint8), rig.T_base_camera)
    tiny = np.zeros(frame.depth.shape, bool)
    tiny[0, 0] = True  # a corner pixel far from the arm
    with pytest.raises(ValueError, match="depth pixels|points"):
        camera_cloud(frame.depth, frame.K, tiny, rig.T_base_camera)


def test_handeye_residual_and_true_error(handeye):
    result, T_true = handeye
    E = invert(T_true) @ result.T_base_camera
    assert result.residual < 2e-3
    assert np.linalg.norm(E[:3, 3]) < 2e-3 and rx.rotation_deg(E) < 0.2
    assert len(result.corners_base) == np.prod(Chessboard().inner)


def test_chessboard_corners_come_in_the_board_order():
    """Detected corners, projected back with the TRUE camera pose, are the board's corners
    in the order of `Chessboard.corners_base` (the colour/orientation disambiguation)."""
    import mujoco

    from russ_sim.registration.scenes import chessboard_spec, compile_spec
    from russ_sim.scene import reset_to_home
    from russ_sim.sensors.camera import camera_pose

    board = Chessboard(center=(0.6, 0.1))
    model = compile_spec(chessboard_spec(board))
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    park_robot(model, data)
    cam = RGBDCamera(model, CameraConfig(width=1024, height=768, depth_noise=False))
    frame = cam.capture(data, np.random.default_rng(0))
    cam.close()
    px = detect_corners(frame.rgb, board)
    cam_pts = apply(invert(camera_pose(model, data)), board.corners_base())
    proj = cam_pts[:, :2] / cam_pts[:, 2:] * frame.K[0, 0] + frame.K[:2, 2]
    assert np.abs(px - proj).max() < 1.0


def test_ct_to_camera_clean_and_noisy(rig):
    rig.place()
    T_true = rig.T_base_phantom()
    for clean, rmse_bound in ((True, 0.35e-3), (False, 1.2e-3)):
        ct = register_ct(rig.cloud(clean=clean))
        E = invert(T_true) @ ct.T_base_ct
        assert ct.result.success, ct.result.reason
        assert ct.result.rmse < rmse_bound
        assert rx.rotation_deg(E) < 1.0 and np.linalg.norm(E[:3, 3]) < 2e-3
        h = ct.result.rmse_history
        assert len(h) >= 3 and h[-1] < h[0]  # recorded per ICP iteration, converging


def test_path_planned_from_the_registered_template(rig, ct_home):
    """Issue 5: the path planned on the template placed by the CT→camera estimate (noisy
    depth) against the true artery and the true skin normal under each pose."""
    from russ_sim.planning import plan_trajectory

    rig.place()
    traj = plan_trajectory(*rx.template_base(ct_home.T_base_ct))
    err = rx.path_error(traj.positions, traj.rotations[:, :, 2], rig.T_base_phantom())
    assert err.lateral_mean < 2e-3
    assert err.normal_max_deg < 3.0 and err.normal_mean_deg < 1.0


def test_reregistration_over_seeded_moves(rig, ct_home):
    """10 seeded moves in the paper's range: the mapped artery within 2 mm / 1°, or the
    failure is reported by the result (never a silent wrong answer)."""
    rig.place()
    T_before = rig.T_base_phantom()
    rng = np.random.default_rng(21)
    within = 0
    for _ in range(10):
        rig.random_move(rng)
        est = reregister(rig.cloud(), ct_home.T_base_ct)
        T_mc_true = rig.T_base_phantom() @ invert(T_before)
        art = apply(T_before, rx.artery_template().points)
        err = np.linalg.norm(apply(est.T_mc, art) - apply(T_mc_true, art), axis=1).max()
        good = err < 2e-3 and rx.rotation_deg(invert(T_mc_true) @ est.T_mc) < 1.0
        assert good or not est.result.success, f"silent failure: {err * 1e3:.1f} mm"
        within += good
    assert within >= 9


def test_e_mc_from_the_detected_marker_matches_the_true_markers(rig, ct_home):
    rig.place()
    before, p_true_before = rig.marker(), rig.marker_true()
    assert np.linalg.norm(before.position_base - p_true_before) < 2e-3  # hand–eye + detection
    for move in ((0.03, -0.04, 15.0), (-0.04, 0.05, -30.0)):
        rig.place(*move)
        est = reregister(rig.cloud(), ct_home.T_base_ct)
        after = rig.marker()
        detected = e_mc(before.position_base, after.position_base, est.T_mc)
        true = e_mc(p_true_before, rig.marker_true(), est.T_mc)
        assert abs(detected - true) < 1e-3
        assert should_resume(detected)


def test_e_mc_equation():
    T = make_transform(Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([0.1, 0.0, 0.0]))
    p = np.array([0.5, 0.1, 0.02])
    assert e_mc(p, apply(T, p[None])[0], T) == pytest.approx(0.0, abs=1e-12)
    assert e_mc(p, apply(T, p[None])[0] + [0.0, 0.005, 0.0], T) == pytest.approx(0.005)
    assert not should_resume(0.012)


def test_marker_not_visible_is_a_clear_error(rig):
    frame = rig.camera.capture(rig.data, rig.rng)  # 512x384: the marker is ~11 px wide
    with pytest.raises(ValueError, match="not visible"):
        detect_marker(frame.rgb, frame.depth, frame.K, rig.T_base_camera)


@pytest.mark.slow
def test_crops_report_rmse_and_true_error(rig):
    rig.place()
    cloud = rig.cloud()
    T_true = rig.T_base_phantom()
    succeeded = 0
    for name, keep in PAPER_CROPS.items():
        pts = crop_principal(cloud.points, keep)
        assert len(pts) < len(cloud.points)
        ct = register_ct(CameraCloud(pts, cloud.plane, cloud.n_bbox, cloud.viewpoint), config=crop_config())
        _, err_max, rot = rx.artery_error(ct.T_base_ct, T_true)
        assert len(ct.result.rmse_history) > 0 or ct.result.reason
        good = err_max < 2e-3 and rot < 1.0
        assert good or not ct.result.success, f"crop {name}: silent failure ({err_max * 1e3:.1f} mm, {rot:.1f} deg)"
        succeeded += good
    assert succeeded >= 3  # the paper's errors grow with the crop too (0.3 … 4.4 mm)


def test_crop_principal_bounds():
    pts = np.column_stack([np.linspace(0, 1, 101), np.zeros(101), np.zeros(101)])
    assert 79 <= len(crop_principal(pts, (0.1, 0.9))) <= 81  # the two boundary points sit on the planes
    with pytest.raises(ValueError, match="0 <= lo < hi <= 1"):
        crop_principal(pts, (0.5, 0.2))


def test_average_depth_keeps_pixels_valid_in_every_frame():
    from russ_sim.registration import average_depth

    a = np.full((4, 5), 1.000, np.float32)
    b = np.full((4, 5), 1.002, np.float32)
    b[1, 2] = 0.0  # invalid in one frame → invalid in the average
    avg = average_depth([a, b])
    assert avg[1, 2] == 0.0 and np.allclose(np.delete(avg.ravel(), 7), 1.001)
    assert average_depth([a]) is not None and np.array_equal(average_depth([a]), a)
    with pytest.raises(ValueError, match="one shape"):
        average_depth([a, np.ones((3, 5), np.float32)])
    with pytest.raises(ValueError, match="at least one"):
        average_depth([])
