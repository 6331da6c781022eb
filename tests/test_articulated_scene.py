"""The articulated arm in the MuJoCo scene: the forearm body, the bent meshes, the parts'
heightfields and the B-mode of a bent arm, against the elbow's NumPy model
(russ_sim.phantom.articulation) and the rest arm."""

import mujoco
import numpy as np
import pytest

from russ_sim.phantom.articulation import Articulation, Elbow
from russ_sim.phantom._articulation_kernel import articulated_points, rest_points
from russ_sim.phantom import ArmPhantom
from russ_sim.scene import SceneConfig, build_model, reset_to_home
from russ_sim.scene.articulated import (FOREARM_BODY, ArmJoint, CutHeightfields, articulation_from_data,
                                        bent_meshes, forearm_mocap_pose, is_articulated)

BENDS = [Articulation(30.0, 0.0), Articulation(0.0, 30.0), Articulation(25.0, -20.0)]


@pytest.fixture(scope="module")
def scene():
    m = build_model(SceneConfig(articulated=True))
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    return m, d


def _bend(m, d, art):
    T = ArmJoint().elbow.forearm_transform(art)
    fa = m.body(FOREARM_BODY).mocapid[0]
    d.mocap_pos[fa], d.mocap_quat[fa] = forearm_mocap_pose(d.mocap_pos[0], d.mocap_quat[0], T)
    mujoco.mj_forward(m, d)
    return T


def _arm_points(n=4000, seed=0):
    """Rest points inside the arm, from its cross-section's centre to the skin, above the
    board, over the whole length."""
    ph = ArmPhantom()
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.24, 0.24, n)
    phi = rng.uniform(0.0, np.pi, n)
    y, z = ph.skin_radius(x, phi)
    zc = ph.ellipse(x)[2]
    s = rng.uniform(0.0, 1.0, n)
    return np.column_stack([x, s * y, zc + s * (z - zc)])


def test_rigid_scene_has_no_forearm():
    assert not is_articulated(build_model())
    with pytest.raises(ValueError, match="with_phantom"):
        SceneConfig(articulated=True, with_phantom=False)


@pytest.mark.parametrize("art", BENDS)
def test_compiled_maps_equal_the_numpy_model(art):
    """The kernels the sensors use are the elbow's map and its inverse (NumPy, tested
    against scipy rotations in test_articulation.py) inside the arm."""
    elbow = Elbow(ArmPhantom())
    p = _arm_points()
    packed = ArmJoint().packed(art)
    q = np.empty_like(p)
    articulated_points(p, packed, q)
    assert np.allclose(q, elbow.articulate(p, art), atol=1e-12)
    back = np.empty_like(q)
    rest_points(q, packed, back)
    assert np.abs(back - p).max() < 1e-9


@pytest.mark.parametrize("art", BENDS)
def test_forearm_body_holds_the_articulation(scene, art):
    m, d = scene
    T = _bend(m, d, art)
    got = articulation_from_data(m, d)
    assert got.flexion_deg == pytest.approx(art.flexion_deg, abs=1e-9)
    assert got.rotation_deg == pytest.approx(art.rotation_deg, abs=1e-9)
    # the forearm's frame is the phantom's moved by the elbow's transform, in {b}
    R_ph = d.xmat[m.body("phantom").id].reshape(3, 3)
    R_fa = d.xmat[m.body(FOREARM_BODY).id].reshape(3, 3)
    assert np.allclose(R_ph.T @ R_fa, T[:3, :3], atol=1e-12)
    assert np.allclose(R_ph.T @ (d.xpos[m.body(FOREARM_BODY).id] - d.xpos[m.body("phantom").id]), T[:3, 3], atol=1e-12)


@pytest.mark.parametrize("art", BENDS)
def test_collision_surface_is_the_bent_skin(scene, art):
    """Where the skin faces up over the elbow (±40 mm), a ray from above meets one of the
    parts' heightfields within the rest field's own resolution of the bent skin mesh (the
    rest field is within 0.15 mm of the rest mesh at p90)."""
    m, d = scene
    _bend(m, d, art)
    bent = bent_meshes(m)
    bent.update(d)
    CutHeightfields(m).update(d)
    mid, va, vn, na, R, t, p, n, q, _ = bent.meshes[0]
    top = np.flatnonzero((np.abs(p[:, 0]) < 0.04) & (n[:, 2] > 0.7) & (p[:, 2] > 0.01))[::3]
    R_ph, o_ph = d.xmat[m.body("phantom").id].reshape(3, 3), d.xpos[m.body("phantom").id]
    groups = np.array([0, 0, 0, 1, 0, 0], np.uint8)  # the collision fields' group only
    errors = []
    for i in top:
        w = o_ph + R_ph @ q[i]
        gid = np.array([-1], np.int32)
        dist = mujoco.mj_ray(m, d, w + np.array([0, 0, 0.1]), np.array([0, 0, -1.0]), groups, 1, -1, gid)
        assert dist > 0, "a ray from above the bent skin met no heightfield"
        errors.append(0.1 - dist)
    e = np.abs(np.array(errors))
    assert np.percentile(e, 90) < 0.5e-3 and e.max() < 2e-3, (np.percentile(e, 90), e.max())


def _place_probe(m, d, p_ph, R_ph_probe, indent_joint, indentation):
    """The probe's site at a pose in the phantom's frame (the B-mode reads only the site,
    the bodies and the indentation), after forward kinematics."""
    mujoco.mj_forward(m, d)
    bid = m.body("phantom").id
    R = d.xmat[bid].reshape(3, 3)
    site = m.site("probe").id
    d.site_xpos[site] = R @ p_ph + d.xpos[bid]
    d.site_xmat[site] = (R @ R_ph_probe).ravel()
    d.qpos[m.jnt_qposadr[m.joint(indent_joint).id]] = -indentation


def _probe_over_artery(x):
    ph = ArmPhantom()
    c = ph.artery_centerline(np.array([x]))[0]
    R = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # x_p along the arm, beam down
    return np.array([x, c[1], float(ph.top_height(x, c[1])[0, 0]) - 0.002]), R


@pytest.mark.parametrize("art", BENDS)
def test_bmode_of_the_bent_forearm_is_the_rest_forearms(scene, art):
    """The forearm beyond the blend is rigid: the probe carried with it sees the image the
    rest arm gives (lookups go back to the same rest points, up to rounding)."""
    from russ_sim.sensors.ultrasound import UltrasoundProbe

    m0 = build_model()
    d0 = mujoco.MjData(m0)
    reset_to_home(m0, d0)
    p, R = _probe_over_artery(0.12)
    _place_probe(m0, d0, p, R, "tissue_indentation", 0.002)
    rest = UltrasoundProbe(m0).render(d0)
    m, d = scene
    T = _bend(m, d, art)
    _place_probe(m, d, T[:3, :3] @ p + T[:3, 3], T[:3, :3] @ R, "forearm_tissue_indentation", 0.002)
    bent = UltrasoundProbe(m).render(d)
    assert rest.vessel_mask.sum() > 500
    assert np.array_equal(bent.coupled, rest.coupled)
    assert np.mean(bent.image == rest.image) > 0.99
    assert np.mean(bent.vessel_mask == rest.vessel_mask) > 0.999


@pytest.mark.parametrize("art", [Articulation(30.0, 0.0), Articulation(20.0, 25.0)])
def test_bmode_over_the_elbow_shows_the_bent_artery(scene, art):
    """Over the crease the tissue bends: the lumen is where the bent centreline crosses
    the image plane (Eq. 2 inverted), within a pixel and a half."""
    from russ_sim.sensors.ultrasound import UltrasoundProbe

    m, d = scene
    _bend(m, d, art)
    elbow = ArmJoint().elbow
    x_rest = 0.004
    c = elbow.artery_centerline(np.array([x_rest - 1e-4, x_rest, x_rest + 1e-4]), art)
    tangent = (c[2] - c[0]) / np.linalg.norm(c[2] - c[0])
    centre = c[1]
    # the probe across the bent artery: its plane normal along the centreline's tangent, beam down-ish
    beam = np.array([0.0, 0.0, -1.0]) - tangent * -tangent[2]
    beam /= np.linalg.norm(beam)
    lat = np.cross(beam, tangent)
    R = np.column_stack([tangent, lat, beam])
    # the face on the bent skin along the beam's line (0.2 mm in: coupled, barely pressed)
    ph = ArmPhantom()
    s = np.linspace(0.005, 0.03, 2501)
    rest = elbow.rest(centre - s[:, None] * beam, art)
    outside = rest[:, 2] > np.array([ph.top_height(x, y)[0, 0] for x, y in rest[:, :2]])
    depth = s[np.argmax(outside)] - 0.0002
    face = centre - beam * depth
    probe = UltrasoundProbe(m)
    _place_probe(m, d, face, R, "tissue_indentation", 0.0)
    f = probe.render(d)
    rows, cols = np.nonzero(f.vessel_mask)
    assert rows.size > 300, "no lumen in the image"
    cfg = probe.config
    u_true = (cfg.aperture / 2 - 0.0) / (cfg.aperture / cfg.width)  # the lumen's centre lies on the plane's centre line
    v_true = (depth - cfg.eps0) / (cfg.depth / cfg.height)
    assert abs(cols.mean() - u_true) < 1.5 and abs(rows.mean() - v_true) < 1.5, (cols.mean() - u_true, rows.mean() - v_true)


@pytest.mark.parametrize("art", [Articulation(30.0, 0.0), Articulation(20.0, -25.0)])
def test_camera_sees_the_bent_skin(art):
    """The Kinect's depth of the bent arm, taken back to the rest arm, lies on the rest
    skin (the analytic surface; the mesh's chords sag 0.02 mm): the renderer draws the
    bent mesh, uploaded after the bend, not the rest one it was made with."""
    from russ_sim.scene.render import RGBDRenderer
    from russ_sim.sensors.camera import camera_pose, depth_to_points, intrinsics

    m = build_model(SceneConfig(articulated=True))
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    renderer = RGBDRenderer(m, 384, 512)
    try:
        renderer.render(d, "kinect")  # the rest mesh uploaded, as a running episode has it
        _bend(m, d, art)
        _, depth = renderer.render(d, "kinect")
        seg = renderer.render_segmentation(d, "kinect")
    finally:
        renderer.close()
    pts_cam = depth_to_points(depth, intrinsics(m, "kinect", 512, 384), seg == m.geom("skin").id)
    T = camera_pose(m, d)
    pts_b = pts_cam @ T[:3, :3].T + T[:3, 3]
    bid = m.body("phantom").id
    R, o = d.xmat[bid].reshape(3, 3), d.xpos[bid]
    pts_ph = (pts_b - o) @ R
    rest = ArmJoint().elbow.rest(pts_ph, art)
    ph = ArmPhantom()
    rest = rest[(rest[:, 2] > 0.005) & (np.abs(rest[:, 0]) < 0.24)]
    zc = ph.ellipse(rest[:, 0])[2]
    phi = np.arctan2(rest[:, 2] - zc, rest[:, 1])
    y, z = ph.skin_radius(rest[:, 0], phi)
    residual = np.hypot(rest[:, 1], rest[:, 2] - zc) - np.hypot(y, z - zc)
    forearm = rest[:, 0] > 0.05
    assert forearm.sum() > 500  # the forearm in view, bent
    assert np.median(np.abs(residual)) < 1e-4 and np.percentile(np.abs(residual), 95) < 5e-4, \
        (np.median(np.abs(residual)), np.percentile(np.abs(residual), 95))


@pytest.mark.parametrize("kind", ["flexion", "rotation", "combined"])
def test_env_bends_the_arm_smoothly_to_a_seeded_target(kind):
    import gymnasium as gym

    kw = dict(move_kind=kind, move_window_s=(0.02, 0.02), move_duration_s=(1.0, 1.0),
              observe_rgb=False, observe_depth=False, observe_bmode=False)
    env = gym.make("russ_sim/MotionAwareScan-v0", **kw)
    obs, info = env.reset(seed=4)
    u = env.unwrapped
    mv = u._moves[0]
    target = mv.bend_after
    lo, hi = u.config.move_flexion_deg
    if kind in ("flexion", "combined"):
        assert lo <= target.flexion_deg <= hi
    else:
        assert target.flexion_deg == 0.0
    r_lo, r_hi = u.config.move_forearm_rotation_deg
    if kind in ("rotation", "combined"):
        assert r_lo <= abs(target.rotation_deg) <= r_hi
    else:
        assert target.rotation_deg == 0.0
    assert (mv.after == mv.before) == (kind != "combined")  # only a combined move moves the board
    from russ_sim.transforms import quat_to_rotvec

    a = np.concatenate([obs["probe_pose"][:3], quat_to_rotvec(obs["probe_pose"][3:]), [0.0]])  # hold
    flexions = []
    for _ in range(120):
        obs, _, _, _, info = env.step(a)
        flexions.append(info["articulation"].copy())
    assert np.allclose(info["articulation"], [target.flexion_deg, target.rotation_deg], atol=1e-12)
    steps = np.abs(np.diff(np.array(flexions), axis=0)).max(axis=0)
    total = np.abs([target.flexion_deg, target.rotation_deg])
    assert np.all(steps <= 1.9 * total * u.control_dt / mv.duration_s + 1e-9)  # minimum jerk: no jumps
    # ground truth per part: the forearm's pose is the phantom's moved by the elbow's transform
    T = ArmJoint().elbow.forearm_transform(target)
    from russ_sim.transforms import quat_to_mat

    R_ph, R_fa = quat_to_mat(info["phantom_pose"][3:]), quat_to_mat(info["forearm_pose"][3:])
    assert np.allclose(R_ph.T @ R_fa, T[:3, :3], atol=1e-9)
    assert np.allclose(R_ph.T @ (info["forearm_pose"][:3] - info["phantom_pose"][:3]), T[:3, 3], atol=1e-9)
    again = gym.make("russ_sim/MotionAwareScan-v0", **kw)
    again.reset(seed=4)
    assert again.unwrapped._moves == u._moves  # same seed, same moves
    env.close()
    again.close()



@pytest.mark.slow
def test_bent_arm_frames_are_the_same_in_the_sensor_process():
    """The sensor process builds the articulated scene too, and the bend travels with
    every state (the forearm's mocap pose): its frames of a flexion move equal the
    in-process ones, pixel for pixel."""
    from russ_sim.envs.scan_env import ScanEnv
    from russ_sim.transforms import quat_to_rotvec

    frames = []
    for process in (False, True):
        env = ScanEnv("fast_scan", move_kind="flexion", move_window_s=(0.05, 0.05), move_duration_s=(0.5, 0.5),
                      sensor_latency_frames=1, sensor_process=process, still_every_s=0.0)
        obs, _ = env.reset(seed=2)
        a = np.concatenate([obs["probe_pose"][:3], quat_to_rotvec(obs["probe_pose"][3:]), [0.0]])
        for _ in range(70):
            obs, _, _, _, info = env.step(a)
        assert info["articulation"][0] > 5.0  # bent by now
        frames.append({k: obs[k].copy() for k in ("rgb", "depth", "bmode")})
        env.close()
    for k in ("rgb", "depth", "bmode"):
        assert np.array_equal(frames[0][k], frames[1][k]), k
