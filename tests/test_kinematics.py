"""Forward kinematics against the iiwa14's DH parameters and the probe frame {p}."""

import mujoco
import numpy as np
import pytest

from russ_sim.control._kernels import rotation_error
from russ_sim.scene import SceneConfig, build_model

# Modified (Craig) DH of the LBR iiwa 14 R820 (KST toolbox; MuJoCo Menagerie kuka_iiwa_14).
DH_ALPHA = [0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2]
DH_D = [0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126]


def dh_flange(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for alpha, d, theta in zip(DH_ALPHA, DH_D, q):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        T = T @ np.array([[ct, -st, 0, 0], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])
    return T


@pytest.mark.parametrize("config", [SceneConfig(with_probe=False, with_phantom=False), SceneConfig()])
def test_flange_matches_dh(config, rng):
    m = build_model(config)
    d = mujoco.MjData(m)
    jids = [m.joint(f"joint{j}").id for j in range(1, 8)]
    lo, hi = m.jnt_range[jids].T
    sid = m.site("flange").id
    for _ in range(50):
        q = rng.uniform(lo, hi)
        d.qpos[m.jnt_qposadr[jids]] = q
        mujoco.mj_kinematics(m, d)
        T = dh_flange(q)
        assert np.linalg.norm(d.site_xpos[sid] - T[:3, 3]) < 1e-3
        # Same flange orientation as DH frame 7 (our MJCF keeps KUKA's axes).
        R_err = d.site_xmat[sid].reshape(3, 3).T @ T[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.1


def test_probe_frame_is_holder_translation_along_flange_z(scene, rng):
    m, d = scene
    f, p = m.site("flange").id, m.site("probe").id
    for _ in range(10):
        d.qpos[:7] = rng.uniform(-1.0, 1.0, 7)
        mujoco.mj_kinematics(m, d)
        Rf = d.site_xmat[f].reshape(3, 3)
        np.testing.assert_allclose(d.site_xmat[p].reshape(3, 3), Rf, atol=1e-12)  # identity rotation
        offset = Rf.T @ (d.site_xpos[p] - d.site_xpos[f])
        np.testing.assert_allclose(offset[:2], 0.0, atol=1e-12)
        assert 0.1 < offset[2] < 0.25


def test_probe_face_geometry(scene_model):
    """Aperture 37.5 mm along probe y; the face's lowest line is the probe site."""
    m = scene_model
    g = m.geom("probe_face").id
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    radius, half_len = m.geom_size[g][:2]
    assert abs(2 * half_len - 0.0375) < 1e-9
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    Rp = d.site_xmat[m.site("probe").id].reshape(3, 3)
    axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
    assert abs(abs(axis @ Rp[:, 1]) - 1) < 1e-9  # capsule axis along probe y
    lowest = d.geom_xpos[g] + radius * Rp[:, 2]
    np.testing.assert_allclose(lowest, d.site_xpos[m.site("probe").id], atol=1e-9)


def test_rotation_error_kernel_matches_mujoco(rng):
    for _ in range(200):
        qa, qb = rng.normal(size=4), rng.normal(size=4)
        qa /= np.linalg.norm(qa)
        qb /= np.linalg.norm(qb)
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, qb)
        ours = np.empty(3)
        rotation_error(qa, R.reshape(3, 3), ours)
        inv = np.empty(4)
        mujoco.mju_negQuat(inv, qb)
        qe = np.empty(4)
        mujoco.mju_mulQuat(qe, qa, inv)
        if qe[0] < 0:
            qe = -qe
        ref = np.empty(3)
        mujoco.mju_quat2Vel(ref, qe, 1.0)
        if np.linalg.norm(ref) < np.pi - 1e-3:
            np.testing.assert_allclose(ours, ref, atol=1e-7)


def test_home_posture_constant_is_the_keyframe(scene_model):
    from russ_sim.control import HOME_QPOS

    np.testing.assert_allclose(scene_model.key("home").qpos[:7], HOME_QPOS, atol=1e-9)


def test_elbow_angle_of_a_probe_pose_is_joint4(scene, rng):
    """The planner's reach check: |q4| from the probe pose alone (law of cosines on the
    shoulder–wrist distance) equals the joint angle MuJoCo's kinematics used."""
    from russ_sim.planning import elbow_angle, reachable
    from russ_sim.planning.reach import JOINT4_LIMIT

    m, d = scene
    p = m.site("probe").id
    jids = [m.joint(f"joint{j}").id for j in range(1, 8)]
    lo, hi = m.jnt_range[jids].T
    assert abs(hi[3] - JOINT4_LIMIT) < 1e-4  # the reach check uses the model's joint 4 range
    for _ in range(50):
        q = rng.uniform(lo, hi)
        d.qpos[m.jnt_qposadr[jids]] = q
        mujoco.mj_kinematics(m, d)
        R = d.site_xmat[p].reshape(3, 3)
        got = elbow_angle(d.site_xpos[p][None], R[:, 2][None])[0]
        assert abs(got - abs(q[3])) < 1e-6
    # a pose just in front of the base at table height needs more elbow than joint 4 has
    down = np.array([[0.0, 0.0, -1.0]])
    assert not reachable(np.array([[0.30, 0.0, 0.06]]), down)[0]
    assert reachable(np.array([[0.60, 0.0, 0.06]]), down)[0]
