"""The arm phantom: documented geometry, a consistent "CT", a collision surface that is the
true bumpy skin, and byte-identical regeneration."""

import hashlib

import mujoco
import numpy as np
import pytest
import trimesh

from russ_sim import paths
from russ_sim.phantom import LABELS, ArmPhantom
from russ_sim.phantom.files import load_ct, phantom_meta
from russ_sim.phantom.generate import generate, heightfield

PH = ArmPhantom()


def test_arm_dimensions_and_taper():
    p = PH.params
    assert p.length == pytest.approx(0.5)
    r = PH.mean_radius(np.array([-0.25, 0.25]))
    assert 0.042 < r[0] < 0.048 and 0.028 < r[1] < 0.032


def test_skin_bumps_are_one_to_four_mm():
    b = PH.bumps()
    assert np.all((np.abs(b.amp) >= 0.001) & (np.abs(b.amp) <= 0.004))
    # The surface really is uneven: along the top line it departs from the smooth
    # ellipse by more than 1 mm somewhere, and never by more than ~2 × 4 mm.
    x = np.linspace(-0.24, 0.24, 400)
    delta = PH.bump_height(x, np.full_like(x, np.pi / 2))
    assert np.abs(delta).max() > 0.001
    assert np.abs(delta).max() < 0.008


def test_artery_length_radius_depth():
    x = PH.artery_stations(441)
    c = PH.artery_centerline(x)
    length = np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))
    assert 0.43 < length < 0.46
    r = PH.artery_radius(x)
    assert r.max() == pytest.approx(0.004) and r.min() == pytest.approx(0.0025)
    depth = PH.top_height(x[::20], np.array([0.0]))[:, 0]  # skin above the artery (approx. y)
    skin_above = np.array([PH.top_height(xi, ci[1])[0, 0] for xi, ci in zip(x, c)])
    d = skin_above - c[:, 2]
    assert d.min() > 0.008 - 1e-4 and d.max() < 0.020 + 1e-4, (d.min(), d.max())
    assert depth.min() > 0


def test_ct_lumen_radius_matches_known_radius():
    ct = load_ct()
    assert ct.spacing == pytest.approx(0.0005)
    for x in (-0.2, -0.05, 0.1, 0.2):
        i = int(round((x - ct.origin[0]) / ct.spacing))
        blood = ct.labels[i] == LABELS["blood"]
        area = blood.sum() * ct.spacing**2
        r_true = PH.artery_radius(ct.origin[0] + i * ct.spacing)
        assert np.sqrt(area / np.pi) == pytest.approx(r_true, rel=0.06)


def _raycaster(mesh: trimesh.Trimesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def _inside(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    import open3d as o3d

    occ = _raycaster(mesh).compute_occupancy(o3d.core.Tensor(pts.astype(np.float32)))
    return occ.numpy().astype(bool)


def test_ct_labels_agree_with_meshes():
    ct = load_ct()
    skin = trimesh.load(paths.PHANTOM_DIR / "arm_skin.stl")
    assert skin.is_watertight
    rng = np.random.default_rng(3)
    pts = rng.uniform([-0.24, -0.05, 0.002], [0.24, 0.05, 0.08], size=(3000, 3))
    inside_mesh = _inside(skin, pts)
    inside_ct = np.isin(ct.label_at(pts), [LABELS[k] for k in ("skin", "fat", "muscle", "bone", "artery_wall", "blood")])
    assert np.mean(inside_mesh == inside_ct) > 0.99
    artery = trimesh.load(paths.PHANTOM_DIR / "arm_artery.stl")
    assert artery.is_watertight
    centre = PH.artery_centerline(np.array([0.0]))[0]
    assert ct.label_at(centre[None])[0] == LABELS["blood"]
    assert _inside(artery, centre[None])[0]


def test_collision_heightfield_is_the_true_skin(scene):
    """Rays onto the collision geom hit the analytic skin (not a convex hull) on the top."""
    m, d = scene
    group = np.zeros(6, np.uint8)
    group[3] = 1
    R = d.xmat[m.body("phantom").id].reshape(3, 3)
    p = d.xpos[m.body("phantom").id]
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(400):
        x, y = rng.uniform(-0.24, 0.24), rng.uniform(-0.02, 0.02)
        start = R @ np.array([x, y, 0.2]) + p
        geom = np.zeros(1, np.int32)
        dist = mujoco.mj_ray(m, d, start, -R[:, 2], group, 1, -1, geom)
        assert geom[0] == m.geom("skin_collision").id
        errs.append((0.2 - dist) - PH.top_height(x, y)[0, 0])
    assert np.max(np.abs(errs)) < 4e-4  # linear interpolation on the 4 mm grid; budget is 1 mm
    # ...and the true skin has valleys a hull would bridge by more than the 1 mm budget.
    skin = trimesh.load(paths.PHANTOM_DIR / "arm_skin.stl")
    hull = skin.convex_hull
    import open3d as o3d

    x = np.linspace(-0.24, 0.24, 200)
    rays = np.column_stack([x, np.zeros_like(x), np.full_like(x, 0.2), np.zeros((len(x), 2)), -np.ones_like(x)])
    t_hit = _raycaster(hull).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    hull_top = 0.2 - t_hit
    assert np.max(hull_top - PH.top_height(x, np.array([0.0]))[:, 0]) > 0.001


def test_heightfield_grid_matches_file(scene_model):
    xs, ys, H = heightfield(PH)
    hid = scene_model.hfield("skin_surface").id
    assert (scene_model.hfield_nrow[hid], scene_model.hfield_ncol[hid]) == H.shape
    stored = scene_model.hfield_data.reshape(H.shape) * scene_model.hfield_size[hid, 2]
    np.testing.assert_allclose(stored, H, atol=1e-5)


def test_meta_documents_parameters():
    meta = phantom_meta()
    assert meta["params"]["artery_length"] == pytest.approx(0.44)
    assert meta["tissue_stiffness_N_per_m"] > 0


@pytest.mark.slow
def test_regeneration_is_byte_identical(tmp_path):
    digests = generate(tmp_path)
    for name, digest in digests.items():
        committed = hashlib.sha256((paths.PHANTOM_DIR / name).read_bytes()).hexdigest()
        assert digest == committed, f"{name} differs from the committed file: rerun scripts/generate_phantom.py"


def test_skin_mesh_is_closed_and_wound_outward():
    """Renderers cull back faces: an inward skin shows the camera the far wall's inside."""
    import trimesh

    from russ_sim.phantom.files import skin_mesh_path

    mesh = trimesh.load(skin_mesh_path())  # STL stores triangles: merge the shared vertices
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # positive signed volume: normals point out
    top = np.argmax(mesh.triangles_center[:, 2])
    assert mesh.face_normals[top, 2] > 0.9
