"""Kinect-like RGB-D camera: geometry against the true skin, noise model, validity masks,
occlusion by the robot, rates and bad input."""

import mujoco
import numpy as np
import open3d as o3d
import pytest
import trimesh

from russ_sim.control.scenarios import approach
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.control import ControlLoop
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.files import skin_mesh_path
from russ_sim.sensors import SEG_CLASSES, CameraConfig, RGBDCamera, depth_to_points
from russ_sim.sensors.camera import camera_pose
from russ_sim.transforms import apply, invert, make_transform


@pytest.fixture(scope="module")
def skin_scene():
    mesh = trimesh.load(skin_mesh_path())
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return sc


def _arm_cloud_distances(m, d, frame, skin_scene):
    """Distance of each arm depth point to the skin mesh, and to the FIRST skin surface on
    the camera ray through it (a point on the far wall, seen through a culled near wall,
    is on the mesh but not where the camera looks)."""
    arm = frame.segmentation == SEG_CLASSES["arm"]
    pts_b = apply(camera_pose(m, d), depth_to_points(frame.depth, frame.K, arm))
    bid = m.body("phantom").id
    T_ph_b = invert(make_transform(d.xmat[bid].reshape(3, 3), d.xpos[bid]))
    pts_ph = apply(T_ph_b, pts_b)
    origin = apply(T_ph_b, camera_pose(m, d)[:3, 3][None])[0]
    ray = pts_ph - origin
    rng_true = np.linalg.norm(ray, axis=1)
    rays = np.hstack([np.broadcast_to(origin, ray.shape), ray / rng_true[:, None]]).astype(np.float32)
    first = skin_scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    on_mesh = skin_scene.compute_distance(o3d.core.Tensor(pts_ph.astype(np.float32))).numpy()
    return on_mesh, np.abs(first - rng_true)


@pytest.mark.parametrize("noise, bound", [(False, 0.5e-3), (True, 2e-3)])
def test_phantom_cloud_lies_on_the_skin(scene, skin_scene, noise, bound):
    m, d = scene
    cam = RGBDCamera(m, CameraConfig(depth_noise=noise))
    frame = cam.capture(d, np.random.default_rng(0), segmentation=True)
    dist, along_ray = _arm_cloud_distances(m, d, frame, skin_scene)
    cam.close()
    assert len(dist) > 1000
    assert np.median(dist) < bound
    assert np.median(along_ray) < 2 * bound  # the visible (near) surface, not the far wall


def test_same_seed_same_frame(scene):
    m, d = scene
    cam = RGBDCamera(m)
    a = cam.capture(d, np.random.default_rng(7))
    b = cam.capture(d, np.random.default_rng(7))
    c = cam.capture(d, np.random.default_rng(8))
    cam.close()
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert np.any(a.depth != c.depth)


def test_capture_is_the_render_plus_bounded_rgb_noise(scene):
    """capture converts the GL read-back in one pass: without noise it is exactly the
    render's image and depth model; with noise every value moves by at most a, about
    symmetrically, and the noise of one seed is the same every time."""
    m, d = scene
    exact = RGBDCamera(m, CameraConfig(rgb_noise=0.0, depth_noise=False))
    noisy = RGBDCamera(m, CameraConfig(depth_noise=False))
    rgb, true = exact._rgbd.render(d, "kinect")
    f = exact.capture(d, np.random.default_rng(0))
    np.testing.assert_array_equal(f.rgb, rgb)
    np.testing.assert_array_equal(f.depth, exact.sense_depth(true, np.random.default_rng(0)))
    g, h = (noisy.capture(d, np.random.default_rng(3)) for _ in range(2))
    exact.close()
    noisy.close()
    np.testing.assert_array_equal(g.rgb, h.rgb)
    np.testing.assert_array_equal(g.depth, f.depth)
    a = int(round(CameraConfig().rgb_noise * np.sqrt(3.0)))
    diff = g.rgb.astype(int) - rgb
    inside = (rgb > a) & (rgb < 255 - a)  # away from the clipping at 0 and 255
    assert np.abs(diff).max() <= a and set(np.unique(diff[inside])) == set(range(-a, a + 1))
    assert abs(diff[inside].mean()) < 0.02 and diff[inside].std() == pytest.approx(np.sqrt(a * (a + 1) / 3), rel=0.02)


def test_depth_noise_model(scene):
    m, d = scene
    cfg = CameraConfig()
    cam = RGBDCamera(m, cfg)
    rng = np.random.default_rng(1)
    _, true = cam._rgbd.render(d, cfg.camera)
    noisy = cam.sense_depth(true, rng)
    cam.close()
    valid = noisy > 0
    # 1 mm quantisation.
    mm = noisy[valid] * 1000.0
    assert np.max(np.abs(mm - np.round(mm))) < 2e-3
    # Random error grows as z²: compare two depth bands.
    err = (noisy - true)[valid]
    z = true[valid]
    near = (z > 0.6) & (z < 0.8)
    far = (z > 1.1) & (z < 1.5)
    assert near.sum() > 1000 and far.sum() > 500
    ratio = err[far].std() / err[near].std()
    expected = (np.mean(z[far] ** 2)) / (np.mean(z[near] ** 2))
    assert ratio == pytest.approx(expected, rel=0.25)
    assert err[near].std() == pytest.approx(cfg.depth_sigma_1m * np.mean(z[near] ** 2), rel=0.3)


def test_invalid_pixels_outside_fov_range_and_at_edges(scene):
    m, d = scene
    cam = RGBDCamera(m)
    f = cam.capture(d, np.random.default_rng(2), segmentation=True)
    _, true = cam._rgbd.render(d, "kinect")
    cam.close()
    # Colour FoV (90°) is wider than the depth NFOV (75°): the side columns are invalid.
    assert np.all(f.depth[:, :5] == 0) and np.all(f.depth[:, -5:] == 0)
    # Far background beyond 3.86 m reads 0.
    assert np.all(f.depth[true > 3.86] == 0)
    # Depth edges: pixels where the true depth jumps > 2 cm to a neighbour are invalid.
    jump = np.zeros_like(true)
    jump[:-1] = np.maximum(jump[:-1], np.abs(np.diff(true, axis=0)))
    jump[1:] = np.maximum(jump[1:], np.abs(np.diff(true, axis=0)))
    edge = (jump > 0.02) & (true < 3.0)
    assert edge.sum() > 100
    assert np.all(f.depth[edge] == 0)
    # The segmented arm's inside is mostly valid.
    arm = f.segmentation == SEG_CLASSES["arm"]
    assert (f.depth[arm] > 0).mean() > 0.8


def test_robot_occludes_the_phantom_in_rgb_and_depth(scene):
    m, d = scene
    loop = ControlLoop(m, d)
    R, p = phantom_pose(m, d)
    approach(loop, skin_point(ArmPhantom(), R, p, 0.05, 0.0), probe_down_quat(R), 5.0)
    cam = RGBDCamera(m, CameraConfig(depth_noise=False, rgb_noise=0.0))
    with_robot = cam._rgbd.render(d, "kinect")
    opt = mujoco.MjvOption()
    opt.geomgroup[2] = 0  # hide the robot's and probe's visual geoms
    without = cam._rgbd.render(d, "kinect", option=opt)
    seg = cam.render_segmentation(d)
    cam.close()
    robot = seg == SEG_CLASSES["robot"]
    # Pixels that see the arm only once the robot is hidden: occluded by the probe/robot.
    arm_depth_behind = without[1]
    occluded = robot & (np.abs(arm_depth_behind - with_robot[1]) > 0.01)
    assert occluded.sum() > 50
    assert np.all(with_robot[1][occluded] < arm_depth_behind[occluded])
    assert np.mean(np.any(with_robot[0][occluded] != without[0][occluded], axis=-1)) > 0.9


def test_frames_come_at_the_configured_rate(scene):
    m, d = scene
    cam = RGBDCamera(m, CameraConfig(fps=30.0))
    rng = np.random.default_rng(0)
    times = []
    for _ in range(200):  # 0.2 s of physics
        frame, new = cam.read(d, rng)
        if new:
            times.append(frame.time)
        mujoco.mj_step(m, d)
    cam.close()
    assert len(times) == 6  # t = 0, 34, 67, 101, 134, 168 ms
    assert np.all(np.diff(times) >= 1 / 30 - 1e-9) and np.all(np.diff(times) < 1 / 30 + 0.0011)


def test_projection_matches_rendering(scene):
    """The probe site projected with K and the true camera pose lands on robot pixels."""
    m, d = scene
    cam = RGBDCamera(m)
    seg = cam.render_segmentation(d)
    x_cam = apply(invert(camera_pose(m, d)), d.site_xpos[m.site("flange").id][None])[0]
    u, v, _ = cam.K @ (x_cam / x_cam[2])
    cam.close()
    assert seg[int(round(v)), int(round(u))] == SEG_CLASSES["robot"]


@pytest.mark.parametrize("w, h", [(0, 0), (-512, -384), (4096, 3072), (512, 200)])
def test_bad_resolution_is_refused(w, h):
    with pytest.raises(ValueError, match="resolution"):
        CameraConfig(width=w, height=h)


def test_layered_capture_is_the_single_pass_capture(scene):
    """The default (layered) camera and one that renders the whole scene in one pass give
    the same frames for the same seed, noise included."""
    m, d = scene
    layered, single = RGBDCamera(m, CameraConfig()), RGBDCamera(m, CameraConfig(layered=False))
    for seed in (0, 1, 2):  # single pass, then the static layer drawn, then reused
        f, g = layered.capture(d, np.random.default_rng(seed)), single.capture(d, np.random.default_rng(seed))
        np.testing.assert_array_equal(f.rgb, g.rgb)
        np.testing.assert_array_equal(f.depth, g.depth)
    layered.close()
    single.close()
