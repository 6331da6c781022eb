"""Sensor error profiles (russ_sim/sensors/errors.py): the Kinect's systematic depth field
has the configured size at 1 m, grows with distance, is smooth, belongs to the device (the
same for every camera of it, another for another device), stays inside the spec, and the
ideal profile adds nothing."""

from __future__ import annotations

import numpy as np
import pytest

from russ_sim.config import ConfigError, load_task
from russ_sim.sensors.camera import CameraConfig
from russ_sim.sensors.errors import PROFILES, SOURCES, camera_errors, depth_bias_field, resolved


def _K(width: int, height: int, fovy_deg: float = 74.3) -> np.ndarray:
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])


def _fov(width, height, K, tilt=6.0, fov=(75.0, 65.0)):
    ax = np.degrees(np.arctan((np.arange(width) - K[0, 2]) / K[0, 0]))
    ay = np.degrees(np.arctan((np.arange(height) - K[1, 2]) / K[1, 1])) - tilt
    return (np.abs(ay)[:, None] <= fov[1] / 2) & (np.abs(ax)[None, :] <= fov[0] / 2)


def test_field_has_the_configured_rms_at_1m_and_is_smooth():
    K = _K(512, 384)
    b = depth_bias_field(K, 512, 384, 3.0, device_seed=0)
    fov = _fov(512, 384, K)
    rms_mm = 1e3 * float(np.sqrt(np.mean(b[fov] ** 2)))  # at z = 1 m the error is b·1 m
    assert 2.7 < rms_mm < 3.3, rms_mm  # unit RMS over directions; the pixels sample them unevenly
    assert 1e3 * np.abs(b[fov]).max() < 11.0 + 1.0  # inside the spec: < 11 mm + 0.1 % of 1 m
    step = max(np.abs(np.diff(b, axis=0)).max(), np.abs(np.diff(b, axis=1)).max())
    assert 1e3 * step < 0.1, "a smooth field: < 0.1 mm between neighbouring pixels at 1 m"
    assert abs(1e3 * b[fov].mean()) < 3.0 and b[fov].std() > 0  # not a constant offset


def test_field_belongs_to_the_device():
    K1, K2 = _K(512, 384), _K(1536, 1152)
    a = depth_bias_field(K1, 512, 384, 3.0, device_seed=0)
    b = depth_bias_field(K2, 1536, 1152, 3.0, device_seed=0)
    # pixel (u, v) of the 512 stream looks where pixel (3u + 1, 3v + 1) of the 1536 still looks
    np.testing.assert_allclose(a, b[1::3, 1::3], atol=2e-7)
    other = depth_bias_field(K1, 512, 384, 3.0, device_seed=1)
    assert np.abs(other - a).max() > 1e-3  # another device, another field
    np.testing.assert_array_equal(a, depth_bias_field(K1, 512, 384, 3.0, device_seed=0))  # repeatable


def test_the_camera_measures_the_biased_distance_growing_with_distance():
    from russ_sim.scene import build_model
    from russ_sim.sensors import CameraConfig, RGBDCamera

    m = build_model()
    exact = RGBDCamera(m, CameraConfig(depth_noise=False, depth_quantum=0.0))
    biased = RGBDCamera(m, CameraConfig(depth_noise=False, depth_quantum=0.0, depth_bias_mm=3.0))
    try:
        rng = np.random.default_rng(0)
        for z in (0.8, 1.6):
            true = np.full((384, 512), z, np.float32)
            d0, d1 = exact.sense_depth(true, rng), biased.sense_depth(true, rng)
            valid = d0 > 0
            np.testing.assert_array_equal(d0[valid], true[valid])
            err = d1[valid] - d0[valid]
            np.testing.assert_allclose(err, (biased._bias * z)[valid], rtol=1e-5, atol=1e-6)
        # the same device with no systematic error is today's camera, bit for bit
        plain = RGBDCamera(m, CameraConfig())
        zero = RGBDCamera(m, CameraConfig(depth_bias_mm=0.0, device_seed=5))
        true = np.random.default_rng(1).uniform(0.6, 1.4, (384, 512)).astype(np.float32)
        np.testing.assert_array_equal(plain.sense_depth(true, np.random.default_rng(2)),
                                      zero.sense_depth(true, np.random.default_rng(2)))
        plain.close(), zero.close()
    finally:
        exact.close(), biased.close()


def test_profiles_and_per_source_overrides():
    assert set(PROFILES) == {"ideal", "realistic"} and all(set(p) == set(SOURCES) for p in PROFILES.values())
    assert all(not v for v in PROFILES["ideal"].values())
    real = load_task("motion_aware_scan", error_profile="realistic")
    assert resolved(real, "depth_bias_mm") == PROFILES["realistic"]["depth_bias_mm"] > 0
    off = load_task("motion_aware_scan", error_profile="realistic", depth_bias_mm=0)
    errs = camera_errors(off)
    assert errs["depth_bias_mm"] == 0.0 and errs["depth_incidence"] is True, "one source off, the others on"
    assert camera_errors(load_task("motion_aware_scan")) == CameraConfig().device_errors(), "ideal: the default camera"
    with pytest.raises(ConfigError, match="depth_flying_pixels.*share"):
        load_task("motion_aware_scan", depth_flying_pixels=1.5)
    with pytest.raises(ConfigError, match="depth_incidence.*bool"):
        load_task("motion_aware_scan", depth_incidence="yes")
    assert resolved(load_task("motion_aware_scan"), "depth_bias_mm") == 0.0
    with pytest.raises(ConfigError, match="depth_bias_mm.*11"):
        load_task("motion_aware_scan", depth_bias_mm=12.0)
    with pytest.raises(ConfigError, match="error_profile.*realistic"):
        load_task("motion_aware_scan", error_profile="noisy")


def test_env_cameras_and_hand_eye_see_the_device_field():
    from russ_sim.envs.scan_env import ScanEnv

    env = ScanEnv(task="static_scan", error_profile="realistic", device_seed=3, moves=0)
    try:
        for cam in (env.camera, env.still_camera):
            assert cam.config.depth_bias_mm == PROFILES["realistic"]["depth_bias_mm"] and cam.config.device_seed == 3
            assert cam._bias is not None
    finally:
        env.close()


def test_probe_calibration_error_offsets_what_the_robot_reports_and_tracks():
    """The robot reports and is commanded in its calibrated probe frame: a held target is
    reached in that frame, while the true probe sits the calibration error away."""
    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.sensors.errors import probe_calibration_offset
    from russ_sim.transforms import quat_to_rotvec

    env = ScanEnv(task="static_scan", probe_calibration_mm=1.0, device_seed=4, moves=0, start_parked=False,
                  observe_rgb=False, observe_depth=False, observe_bmode=False, still_every_s=0.0)
    e = probe_calibration_offset(env.config)
    assert abs(np.linalg.norm(e) - 1e-3) < 1e-12
    obs, _ = env.reset(seed=0)
    target = obs["probe_pose"].copy()
    target[2] += 0.03  # 3 cm up, in free space
    action = np.concatenate([target[:3], quat_to_rotvec(target[3:]), [0.0]])
    for _ in range(300):
        obs, *_ = env.step(action)
    true = env.true_probe_pose()
    R = env.data.site_xmat[env._probe_site].reshape(3, 3)
    np.testing.assert_allclose(obs["probe_pose"][:3], true[:3] + R @ e, atol=1e-12)
    assert np.linalg.norm(obs["probe_pose"][:3] - target[:3]) < 2e-4, "the calibrated frame reaches the target"
    assert abs(np.linalg.norm(true[:3] - target[:3]) - 1e-3) < 2e-4, "the true probe is 1 mm away"
    env.close()
    ideal = load_task("static_scan")
    assert not probe_calibration_offset(ideal).any()


def test_icp_experiments_image_with_the_episode_device():
    """`russ-sim sweep icp-crop --set error_profile=realistic`: the rig switches to a camera
    of that device and to the hand–eye estimate made with it; back to ideal, today's camera."""
    from russ_sim.experiments.paper import _rig

    rig = _rig(0, {"error_profile": "realistic"})
    assert rig.camera.config.depth_bias_mm == PROFILES["realistic"]["depth_bias_mm"]
    T_real = rig.T_base_camera.copy()
    rig = _rig(1, {})
    assert rig.camera.config.depth_bias_mm == 0.0 and rig._device == CameraConfig().device_errors()
    assert np.linalg.norm(T_real[:3, 3] - rig.T_base_camera[:3, 3]) > 1e-3, "each device has its own hand–eye"
    # the process's rig stays open for the other experiments' tests, back on the ideal device


def _plane_depth(K, width, height, normal, point):
    """Exact depth of the plane through `point` with `normal` (camera frame), per pixel."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], axis=-1)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    return (np.dot(point, n) / (rays @ n)).astype(np.float32)


def _camera(**kw):
    from russ_sim.scene import build_model
    from russ_sim.sensors import RGBDCamera

    return RGBDCamera(build_model(), CameraConfig(depth_quantum=0.0, **kw))


def test_depth_noise_grows_as_one_over_cos_incidence():
    """A plane at 1 m tilted by θ about the camera's x axis: the random error at the image
    centre (where the ray is the optical axis) is σ₁/cos θ with the incidence model, σ₁ without."""
    cam = _camera(depth_incidence=True)
    try:
        K = cam.K
        rng = np.random.default_rng(0)
        centre = (slice(182, 202), slice(246, 266))
        for theta in (0.0, 45.0, 60.0):
            t = np.radians(theta)
            true = _plane_depth(K, 512, 384, (0.0, np.sin(t), -np.cos(t)), (0.0, 0.0, 1.0))
            reps = np.stack([cam.sense_depth(true, rng)[centre] - true[centre] for _ in range(30)])
            sigma = float(reps.std())
            expected = cam.config.depth_sigma_1m / np.cos(t)  # z ≈ 1 m at the centre
            assert abs(sigma / expected - 1) < 0.1, (theta, sigma, expected)
    finally:
        cam.close()


def test_multipath_reads_deeper_in_a_concave_junction_only():
    """A 90° groove (two planes meeting 1 m away, opening to the camera) reads deeper near
    its floor; a ridge of the same planes, and a flat plane, read no deeper."""
    cam = _camera(depth_noise=False, depth_multipath_mm=3.0)
    try:
        K = cam.K
        flat = _plane_depth(K, 512, 384, (0.0, 0.0, -1.0), (0.0, 0.0, 1.0))
        a = _plane_depth(K, 512, 384, (0.0, 1.0, -1.0), (0.0, 0.0, 1.0))
        b = _plane_depth(K, 512, 384, (0.0, -1.0, -1.0), (0.0, 0.0, 1.0))
        groove, ridge = np.minimum(a, b), np.maximum(a, b)  # the nearer planes leave the centre deepest: a groove
        rng = np.random.default_rng(0)
        for true, deeper in ((flat, False), (ridge, False), (groove, True)):
            d = cam.sense_depth(true, rng)
            err = (d - true)[d > 0]
            floor = (d - true)[190:194, 250:262]  # the groove's floor runs along the image centre row
            if deeper:
                assert abs(1e3 * float(floor.mean()) - 3.0) < 0.05, "full offset at the floor"
                assert err.min() >= -1e-6 and 1e3 * err.max() <= 3.0 + 1e-3
                assert (err > 1e-4).mean() < 0.2, "only near the floor"
            else:
                assert np.abs(err).max() < 1e-6
    finally:
        cam.close()


def test_flying_pixels_mix_the_two_sides_of_a_depth_edge():
    """A board 0.8 m away in front of a wall at 1.0 m: the edge pixels are dropped without
    flying pixels; with them, the configured share reports a depth between the two, the same
    pixels at the same depths in every frame of the still scene."""
    step = np.full((384, 512), 1.0, np.float32)
    step[:, :256] = 0.8
    edge = np.zeros(step.shape, bool)
    edge[:, 255:257] = True  # the pixels with a neighbour across the jump
    for share in (0.0, 0.3, 1.0):
        cam = _camera(depth_noise=False, depth_flying_pixels=share)
        try:
            d = cam.sense_depth(step, np.random.default_rng(0))
            # a still edge flies the same way in every frame (the mix is the pixel's, not the frame's)
            np.testing.assert_array_equal(d, cam.sense_depth(step, np.random.default_rng(1)))
        finally:
            cam.close()
        fov = cam._fov_mask
        kept = (d > 0) & edge & fov
        assert abs(kept.sum() / (edge & fov).sum() - share) < 0.05, share
        assert np.all((d[kept] > 0.8) & (d[kept] < 1.0) | np.isclose(d[kept], 0.8) | np.isclose(d[kept], 1.0))
        np.testing.assert_array_equal(d[~edge & fov], step[~edge & fov])  # away from the edge: exact


def test_joint_offsets_the_robot_reads_and_tracks_with():
    """Encoder zero offsets: the robot reads true + offset angles, reports the forward
    kinematics of what it reads, and reaches a target in that belief; the true probe sits
    where the true angles put it, millimetres away (an uncalibrated arm)."""
    import mujoco

    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.sensors.errors import joint_offsets
    from russ_sim.transforms import quat_to_mat, quat_to_rotvec

    env = ScanEnv(task="static_scan", joint_offset_deg=0.5, device_seed=4, moves=0, start_parked=False,
                  observe_rgb=False, observe_depth=False, observe_bmode=False, still_every_s=0.0)
    dq = joint_offsets(env.config)
    assert 0.1 < np.degrees(np.sqrt(np.mean(dq**2))) < 1.0
    np.testing.assert_array_equal(dq, joint_offsets(env.config))  # fixed per device
    obs, _ = env.reset(seed=0)
    target = obs["probe_pose"].copy()
    target[2] += 0.03
    action = np.concatenate([target[:3], quat_to_rotvec(target[3:]), [0.0]])
    for _ in range(300):
        obs, *_ = env.step(action)
    q_true = env.data.qpos[env._joint_qpos]
    np.testing.assert_allclose(obs["joint_pos"], q_true + dq, atol=1e-12)
    # the reported pose is FK of the read angles, computed here on a fresh MjData
    b = mujoco.MjData(env.model)
    b.qpos[:] = env.data.qpos
    b.qpos[env._joint_qpos] += dq
    mujoco.mj_kinematics(env.model, b)
    np.testing.assert_allclose(obs["probe_pose"][:3], b.site_xpos[env._probe_site], atol=1e-12)
    assert np.linalg.norm(obs["probe_pose"][:3] - target[:3]) < 3e-4, "the belief reaches the target"
    R_err = quat_to_mat(obs["probe_pose"][3:]).T @ quat_to_mat(target[3:])
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.1
    true = env.true_probe_pose()
    gap = np.linalg.norm(true[:3] - target[:3])
    assert 2e-3 < gap < 3e-2, f"the true probe is {1e3 * gap:.1f} mm off"
    env.close()
    ideal = ScanEnv(task="static_scan", moves=0, observe_rgb=False, observe_depth=False, observe_bmode=False)
    assert ideal._believed is None and not joint_offsets(ideal.config).any()
    ideal.close()


def test_link_errors_the_robot_model_holds():
    """Link frame errors: the robot reports the forward kinematics of its model's links (the
    nominal offsets + the device's errors), computed here on an independently perturbed copy
    of the model; it reaches a target in that belief while the true probe is elsewhere."""
    import copy

    import mujoco

    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.sensors.errors import ROBOT_LINKS, link_errors
    from russ_sim.transforms import quat_to_rotvec

    env = ScanEnv(task="static_scan", link_length_mm=0.5, joint_offset_deg=0.0, device_seed=2, moves=0,
                  start_parked=False, observe_rgb=False, observe_depth=False, observe_bmode=False, still_every_s=0.0)
    e = link_errors(env.config)
    assert e.shape == (len(ROBOT_LINKS), 3) and 0.3 < 1e3 * np.sqrt(np.mean(e**2)) < 0.8
    np.testing.assert_array_equal(e, link_errors(env.config))  # fixed per device
    obs, _ = env.reset(seed=0)
    target = obs["probe_pose"].copy()
    target[1] += 0.02
    action = np.concatenate([target[:3], quat_to_rotvec(target[3:]), [0.0]])
    for _ in range(300):
        obs, *_ = env.step(action)
    model = copy.deepcopy(env.model)
    for name, d in zip(ROBOT_LINKS, e):
        model.body(name).pos += d
    b = mujoco.MjData(model)
    b.qpos[:] = env.data.qpos
    mujoco.mj_kinematics(model, b)
    np.testing.assert_allclose(obs["probe_pose"][:3], b.site_xpos[model.site("probe").id], atol=1e-12)
    np.testing.assert_allclose(obs["joint_pos"], env.data.qpos[env._joint_qpos], atol=1e-12)  # encoders exact
    assert np.linalg.norm(obs["probe_pose"][:3] - target[:3]) < 3e-4, "the belief reaches the target"
    gap = np.linalg.norm(env.true_probe_pose()[:3] - target[:3])
    assert 5e-4 < gap < 1e-2, f"the true probe is {1e3 * gap:.2f} mm off"
    env.close()


def _held(**settings):
    """(env, force readings (N)) of a probe held still in free air for 1.5 s (the last 1 s)."""
    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.transforms import quat_to_rotvec

    env = ScanEnv(task="static_scan", moves=0, start_parked=False, observe_rgb=False, observe_depth=False,
                  observe_bmode=False, still_every_s=0.0, **settings)
    obs, _ = env.reset(seed=3)
    p = obs["probe_pose"]
    action = np.concatenate([p[:3], quat_to_rotvec(p[3:]), [0.0]])
    out = []
    for k in range(150):
        obs, *_ = env.step(action)
        if k >= 50:
            out.append(obs["wrench"][:3].copy())
    return env, np.array(out)


def _hold_wrench(**settings) -> np.ndarray:
    """Wrench readings (N) of a probe held still in free air, the probe Jacobian, its rotation
    and the torque sensors' error."""
    env, out = _held(**settings)
    J = env.loop._dyn.jac  # (6, nv) at the probe site, this state
    R = env.data.site_xmat[env._probe_site].reshape(3, 3)
    dof = env.loop.index.dof
    err = env.loop.torque_sensor_error
    env.close()
    return out, J[:, dof], R, err


def test_torque_sensor_offsets_and_noise_reach_the_wrench_estimate():
    """Joint torque sensor errors: in free air the true external wrench is zero, so the
    estimate settles at the offsets mapped through (Jᵀ)⁺ (τ_ext = τ_model − τ_meas = −offset);
    the noise adds a spread with zero mean, repeatable under the episode's seed."""
    ideal, *_ = _hold_wrench()
    assert np.abs(ideal).max() < 1e-6, "exact sensors: no wrench in free air"
    biased, J, R, err = _hold_wrench(torque_offset_nm=0.3, torque_noise_nm=0.0)
    wrench = np.linalg.pinv(J.T) @ (-err.offset)  # [F; τ] in {b}
    np.testing.assert_allclose(biased.mean(axis=0), R.T @ wrench[:3], atol=0.05)
    assert np.linalg.norm(R.T @ wrench[:3]) > 0.5, "an offset of this size is felt at the probe"
    assert biased.std(axis=0).max() < 0.02
    noisy, *_ = _hold_wrench(torque_offset_nm=0.0, torque_noise_nm=0.1)
    assert np.abs(noisy.mean(axis=0)).max() < 0.1 and 0.05 < noisy.std(axis=0).max() < 1.0
    again, *_ = _hold_wrench(torque_offset_nm=0.0, torque_noise_nm=0.1)
    np.testing.assert_array_equal(noisy, again)  # same seed, same draws


def test_the_wrench_estimate_maps_torques_with_the_robots_own_jacobian():
    """With encoder offsets the robot's Jacobian and probe rotation are those of the angles
    it reads: the free-air estimate of the torque offsets is (J_bᵀ)⁺ of them in the believed
    probe frame (J_b computed here on a fresh MjData at the read angles), not the true one."""
    import mujoco

    from russ_sim.sensors.errors import joint_offsets

    env, out = _held(torque_offset_nm=0.3, torque_noise_nm=0.0, joint_offset_deg=2.0, device_seed=5)
    dof, site = env.loop.index.dof, env._probe_site
    offset = env.loop.torque_sensor_error.offset
    b = mujoco.MjData(env.model)
    b.qpos[:] = env.data.qpos
    b.qpos[env._joint_qpos] += joint_offsets(env.config)
    mujoco.mj_kinematics(env.model, b)
    mujoco.mj_comPos(env.model, b)
    jac = np.zeros((6, env.model.nv))
    mujoco.mj_jacSite(env.model, b, jac[:3], jac[3:], site)

    def felt(J, R):
        return R.T @ (np.linalg.pinv(J[:, dof].T) @ (-offset))[:3]

    believed = felt(jac, b.site_xmat[site].reshape(3, 3))
    true = felt(env.loop._dyn.jac, env.data.site_xmat[site].reshape(3, 3))
    env.close()
    mean = np.mean(out, axis=0)
    np.testing.assert_allclose(mean, believed, atol=0.01)
    assert np.linalg.norm(true - believed) > 0.03 and np.linalg.norm(mean - true) > 0.03


def test_rgb_extrinsic_error_moves_the_colour_by_its_homography():
    """Colour-to-depth extrinsic error: the colour image lands on the depth pixels rotated by
    the device's δR, i.e. warped by K·δR·K⁻¹; the depth image is untouched. Checked on the
    chessboard's detected corners, which move by that homography."""
    import cv2
    import mujoco

    from russ_sim.registration.handeye import Chessboard, detect_corners, park_robot
    from russ_sim.registration.scenes import chessboard_spec, compile_spec
    from russ_sim.scene.compose import reset_to_home
    from russ_sim.sensors.camera import RGBDCamera
    from russ_sim.sensors.errors import extrinsic_rotation

    board = Chessboard()
    model = compile_spec(chessboard_spec(board))
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    park_robot(model, data)
    frames = {}
    for deg in (0.0, 0.5):
        cam = RGBDCamera(model, CameraConfig(width=1024, height=768, rgb_noise=0.0, depth_noise=False,
                                             rgb_extrinsic_deg=deg, device_seed=5))
        frames[deg] = cam.capture(data, np.random.default_rng(0))
        cam.close()
    np.testing.assert_array_equal(frames[0.0].depth, frames[0.5].depth)
    K = frames[0.0].K
    H = K @ extrinsic_rotation(0.5, 5) @ np.linalg.inv(K)
    c0 = detect_corners(frames[0.0].rgb, board).reshape(-1, 2)
    c1 = detect_corners(frames[0.5].rgb, board).reshape(-1, 2)
    expected = cv2.perspectiveTransform(c0.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    shift = np.linalg.norm(c1 - c0, axis=1)
    assert shift.mean() > 2.0, f"a 0.5° error moves the corners by pixels, got {shift.mean():.2f}"
    assert np.abs(c1 - expected).max() < 0.3


def test_exposure_blurs_a_moving_phantom_only_where_it_swept():
    """Motion blur: with the phantom 8 mm further along at the end of the exposure than at
    its start, the colour frame changes from an instantaneous one only where the phantom
    (arm and board) swept, between its outlines at the two instants, and inside it (its
    texture moves too), and is the same elsewhere; a phantom that
    did not move is not blurred; the depth is this instant's."""
    import cv2
    import mujoco

    from russ_sim.scene import build_model
    from russ_sim.scene.compose import reset_to_home
    from russ_sim.sensors.camera import SEG_CLASSES, RGBDCamera

    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    mujoco.mj_forward(model, data)
    mid = model.body("phantom").mocapid[0]
    start = (data.mocap_pos.copy(), data.mocap_quat.copy())
    data.mocap_pos[mid, 0] += 0.008
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    cfg = dict(rgb_noise=0.0, depth_noise=False)
    sharp_cam = RGBDCamera(model, CameraConfig(**cfg))
    blur_cam = RGBDCamera(model, CameraConfig(rgb_exposure_ms=33.0, **cfg))
    try:
        sharp = sharp_cam.capture(data, np.random.default_rng(0), segmentation=True)
        blurred = blur_cam.capture(data, np.random.default_rng(0), exposure_start=start)
        still = blur_cam.capture(data, np.random.default_rng(0), exposure_start=None)
        d0 = mujoco.MjData(model)
        mujoco.mj_copyData(d0, model, data)
        d0.mocap_pos[:], d0.mocap_quat[:] = start
        mujoco.mj_kinematics(model, d0)
        seg0 = sharp_cam.render_segmentation(d0)
    finally:
        sharp_cam.close()
        blur_cam.close()
    np.testing.assert_array_equal(still.rgb, sharp.rgb)
    np.testing.assert_array_equal(blurred.depth, sharp.depth)
    moving = (SEG_CLASSES["arm"], SEG_CLASSES["board"])  # the phantom body: arm, board and marker
    arm1, arm0 = np.isin(sharp.segmentation, moving), np.isin(seg0, moving)
    swept = (arm0 ^ arm1).astype(np.uint8)
    near = cv2.dilate(swept, np.ones((5, 5), np.uint8)).astype(bool)
    changed = np.any(blurred.rgb != sharp.rgb, axis=2)
    assert swept.sum() > 200, "an 8 mm shift sweeps a band of pixels"
    assert changed[swept.astype(bool)].mean() > 0.6, "the swept band is blurred"
    assert not changed[~(near | arm0 | arm1)].any(), "nothing else changes"
