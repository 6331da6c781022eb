"""Scan-path planning against known geometry: tubes, planes, the phantom's true artery and skin."""

import numpy as np
import pytest
from russ_sim.experiments import rig as rx
from scipy.spatial.transform import Rotation

from russ_sim.planning import (
    centerline,
    map_trajectory,
    plan_trajectory,
    project_to_skin,
    skin_normals,
)
from russ_sim.transforms import apply, make_transform


def _tube(axis_fn, n_s=200, n_ring=24, radius=0.003, length=0.3):
    s = np.linspace(0, length, n_s)
    c = axis_fn(s)
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    # Straight-ish tubes: rings in the y–z plane around the centre line.
    ring = np.stack([np.zeros_like(ang), np.cos(ang), np.sin(ang)], axis=1) * radius
    return (c[:, None, :] + ring[None]).reshape(-1, 3), c


def test_centerline_of_a_tube_follows_its_axis():
    axis_fn = lambda s: np.column_stack([s, 0.004 * np.sin(8 * s), 0.01 + 0 * s])
    pts, _ = _tube(axis_fn)
    centres = centerline(pts, bin_width=0.01)
    assert 28 <= len(centres) <= 31
    # Each centre lies on the axis curve (within the bin's chord sag).
    axis = axis_fn(np.linspace(0, 0.3, 30001))
    d = np.min(np.linalg.norm(centres[:, None, :] - axis[None], axis=2), axis=1)
    assert d.max() < 2e-4
    assert np.all(np.diff(centres[:, 0]) > 0) or np.all(np.diff(centres[:, 0]) < 0)  # ordered along the axis


def test_centerline_bad_input():
    with pytest.raises(ValueError, match="bin_width"):
        centerline(np.zeros((100, 3)), bin_width=0.0)
    with pytest.raises(ValueError, match="points"):
        centerline(np.zeros((4, 3)))


def test_project_to_skin_lands_on_the_surface():
    """On a horizontal plane of skin points the key point is right above the centre."""
    g = np.arange(-0.05, 0.0501, 0.002)
    X, Y = np.meshgrid(g, g)
    skin = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 0.07)])
    key = project_to_skin(np.array([[0.011, -0.013, 0.05]]), skin)
    assert np.allclose(key[0], [0.011, -0.013, 0.07], atol=1.5e-3)
    with pytest.raises(ValueError, match="z_rule"):
        project_to_skin(key, skin, z_rule="median")


def test_skin_normals_follow_a_curved_bump():
    """A 4 mm bump of sigma 7 mm (near the phantom's sharpest: 4 mm, sigma 6–18 mm) sampled
    every ~2.7 mm, each sample carrying the normal of a coarse facet (its cell's chord): the
    fitted normal at arbitrary points stays within 1° of the analytic one, with and without
    normals (the neighbours' mean facet normal misses by up to 3.3°)."""
    rng = np.random.default_rng(0)
    h = lambda x, y: 0.07 + 0.004 * np.exp(-(x ** 2 + y ** 2) / (2 * 0.007 ** 2))
    g = np.arange(-0.03, 0.0301, 0.0027)
    X, Y = np.meshgrid(g, g)
    x, y = X.ravel() + rng.uniform(-6e-4, 6e-4, X.size), Y.ravel() + rng.uniform(-6e-4, 6e-4, X.size)
    skin = np.column_stack([x, y, h(x, y)])
    e = 1.25e-3  # facet-like normals: finite differences over a 2.5 mm cell
    facet = np.column_stack([-(h(x + e, y) - h(x - e, y)) / (2 * e), -(h(x, y + e) - h(x, y - e)) / (2 * e), np.ones_like(x)])
    facet /= np.linalg.norm(facet, axis=1, keepdims=True)
    q = rng.uniform(-0.015, 0.015, (40, 2))
    qp = np.column_stack([q, h(q[:, 0], q[:, 1])])
    d = 1e-6
    true = np.column_stack([-(h(q[:, 0] + d, q[:, 1]) - h(q[:, 0] - d, q[:, 1])) / (2 * d),
                            -(h(q[:, 0], q[:, 1] + d) - h(q[:, 0], q[:, 1] - d)) / (2 * d), np.ones(len(q))])
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    for normals in (facet, None):
        n = skin_normals(qp, skin, normals, k=5)
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and np.all(n[:, 2] > 0)
        assert np.degrees(np.arccos(np.clip(np.sum(n * true, axis=1), -1, 1))).max() < 1.0


@pytest.fixture(scope="module")
def true_template():
    """The template placed with the TRUE phantom pose: isolates planning from registration."""
    rig = rx.Rig(np.eye(4))
    T = rig.T_base_phantom()
    rig.close()
    return T, rx.template_base(T)


def test_planned_path_follows_the_true_artery_on_the_skin(true_template):
    T_base_phantom, (art, skin, normals) = true_template
    traj = plan_trajectory(art, skin, normals)
    err = rx.path_error(traj.positions, traj.rotations[:, :, 2], T_base_phantom)
    assert err.lateral_mean < 2e-3 and err.lateral_max < 3e-3
    assert err.normal_max_deg < 3.0  # every pose's z_p within 3° of the true skin normal (issue 5)
    assert err.normal_mean_deg < 1.0
    # Evenly spaced and long: the artery is 440 mm.
    steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    assert np.abs(steps - 0.002).max() < 0.5e-3
    assert traj.arc_length[-1] > 0.4


def test_column_rule_beats_the_global_z_max_on_a_tapering_arm(true_template):
    """(ours) z_max over the skin right above each centre vs the paper's global z_max."""
    T_base_phantom, (art, skin, normals) = true_template
    ours = rx.path_error(*_pos_z(plan_trajectory(art, skin, normals)), T_base_phantom)
    paper = rx.path_error(*_pos_z(plan_trajectory(art, skin, normals, z_rule="global")), T_base_phantom)
    assert ours.lateral_mean < paper.lateral_mean


def _pos_z(traj):
    return traj.positions, traj.rotations[:, :, 2]


def test_probe_frames_are_right_handed_and_cut_the_artery_across(true_template):
    _, (art, skin, normals) = true_template
    traj = plan_trajectory(art, skin, normals)
    R = traj.rotations
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, :, 2], -traj.normals, atol=1e-9)  # z_p into the skin
    tangent = np.gradient(traj.positions, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    assert np.median(np.abs(np.einsum("ij,ij->i", R[:, :, 0], tangent))) > 0.99  # x_p along the path
    q = traj.quaternions()
    assert q.shape == (len(R), 4) and np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_map_trajectory_moves_the_rest_of_the_path(true_template):
    _, (art, skin, normals) = true_template
    traj = plan_trajectory(art, skin, normals)
    T = make_transform(Rotation.from_euler("z", 40, degrees=True).as_matrix(), np.array([0.03, -0.05, 0.0]))
    start = len(traj.positions) // 3
    mapped = map_trajectory(traj, T, start)
    assert len(mapped.positions) == len(traj.positions) - start
    assert np.allclose(mapped.positions, apply(T, traj.positions[start:]))
    assert np.allclose(mapped.rotations, T[:3, :3] @ traj.rotations[start:])
    with pytest.raises(ValueError, match="4x4"):
        map_trajectory(traj, np.eye(3))
    with pytest.raises(ValueError, match="start"):
        map_trajectory(traj, T, len(traj.positions))
