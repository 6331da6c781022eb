"""The elbow's kinematics (russ_sim.phantom.articulation) against rigid-body truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from russ_sim.phantom import LABELS, ArmPhantom
from russ_sim.phantom.articulation import (
    BLEND_HALF_WIDTH,
    FLEXION_MAX_DEG,
    FOREARM,
    UPPER_ARM,
    Articulation,
    Elbow,
)

PH = ArmPhantom()
ELBOW = Elbow(PH)


def _arm_points(x_lo: float, x_hi: float, n: int = 3000, seed: int = 0) -> np.ndarray:
    """Points filling the arm between stations x_lo and x_hi: its skin and its inside."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(x_lo, x_hi, n)
    phi = rng.uniform(0.0, np.pi, n)
    frac = rng.uniform(0.0, 1.0, n)
    y, z = PH.skin_radius(x, phi)
    _, _, zc = PH.ellipse(x)
    inside = np.stack([x, frac * y, zc + frac * (z - zc)], axis=-1)
    return np.concatenate([inside, np.stack([x, y, z], axis=-1)])


def _rigid(art: Articulation) -> np.ndarray:
    """The forearm's transform built independently: rotate about the forearm's axis
    through J (x), then flex about the elbow axis through J (y); flexion lifts the hand."""
    J = ELBOW.centre
    R = (Rotation.from_euler("y", -art.flexion_deg, degrees=True)
         * Rotation.from_euler("x", art.rotation_deg, degrees=True)).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, J - R @ J
    return T


def test_the_elbow_is_on_the_humerus_axis_at_the_elbow_station():
    """Against the generated CT: the humerus's bone voxels just proximal of the elbow (the
    forearm's bones begin 10 mm before it) are centred on the elbow's centre."""
    from russ_sim.phantom.files import load_ct

    ct = load_ct()
    x = PH.params.elbow_x - 0.015
    i = int(round((x - ct.origin[0]) / ct.spacing))
    j, k = np.nonzero(ct.labels[i] == LABELS["bone"])
    assert len(j) > 50
    centroid = ct.origin[1:] + np.array([j.mean(), k.mean()]) * ct.spacing
    assert ELBOW.centre[0] == PH.params.elbow_x
    assert centroid == pytest.approx(ELBOW.centre[1:], abs=1e-3)  # two voxels: the arm tapers over the 15 mm


@pytest.mark.parametrize("flexion, rotation", [(30.0, 0.0), (0.0, 25.0), (20.0, -40.0), (40.0, 80.0)])
def test_the_upper_arm_stays_and_the_forearm_moves_rigidly(flexion, rotation):
    art = Articulation(flexion, rotation)
    h = BLEND_HALF_WIDTH
    upper = _arm_points(-PH.params.length / 2, -h)
    assert np.array_equal(ELBOW.articulate(upper, art), upper)
    fore = _arm_points(h, PH.params.length / 2)
    T = _rigid(art)
    assert ELBOW.articulate(fore, art) == pytest.approx(fore @ T[:3, :3].T + T[:3, 3], abs=1e-12)
    assert ELBOW.forearm_transform(art) == pytest.approx(T, abs=1e-12)
    hand = np.array([[PH.params.length / 2, 0.0, 0.03]])
    assert (ELBOW.articulate(hand, art)[0, 2] > hand[0, 2]) == (flexion > 0)  # flexion lifts the hand


@pytest.mark.parametrize("flexion, rotation", [(30.0, 0.0), (15.0, 30.0), (40.0, -80.0)])
def test_the_artery_follows_the_joint_exactly_and_stays_continuous(flexion, rotation):
    art = Articulation(flexion, rotation)
    x = PH.artery_stations(881)  # 0.5 mm apart
    rest = PH.artery_centerline(x)
    moved = ELBOW.artery_centerline(x, art)
    R = _rigid(art)[:3, :3]
    h = BLEND_HALF_WIDTH
    far = x > h  # the forearm's artery: its every segment turned by the joint's rotation
    seg_rest, seg_moved = np.diff(rest[far], axis=0), np.diff(moved[far], axis=0)
    assert seg_moved == pytest.approx(seg_rest @ R.T, abs=1e-12)
    if rotation == 0.0:  # pure flexion: the distal artery's direction tilts by exactly θ about y
        d0, d1 = rest[-1] - rest[far][0], moved[-1] - moved[far][0]
        ang = np.degrees(np.arctan2(d1[2], d1[0]) - np.arctan2(d0[2], d0[0]))
        assert ang == pytest.approx(flexion, abs=1e-9)
    near = x < -h
    assert np.array_equal(moved[near], rest[near])
    # continuous across the elbow: neighbouring stations 0.5 mm apart stay 0.1–0.75 mm apart
    # (the bend's inner side shortens, a twist stretches the off-axis artery)
    step = np.linalg.norm(np.diff(moved, axis=0), axis=1)
    assert step.max() < 0.75e-3 and step.min() > 0.1e-3, (step.min(), step.max())


@pytest.mark.parametrize("flexion, rotation", [(10.0, 0.0), (30.0, 25.0), (40.0, -60.0)])
def test_rest_inverts_articulate(flexion, rotation):
    art = Articulation(flexion, rotation)
    p = _arm_points(-0.08, 0.08, seed=1)
    q = ELBOW.articulate(p, art)
    assert ELBOW.rest(q, art) == pytest.approx(p, abs=1e-12)


def test_the_blend_does_not_fold_within_the_twins_range_and_folds_past_it():
    p = _arm_points(-1.2 * BLEND_HALF_WIDTH, 1.2 * BLEND_HALF_WIDTH, n=6000, seed=2)
    for flexion in np.arange(0.0, FLEXION_MAX_DEG + 1e-9, 5.0):
        assert ELBOW.fold_margin(p, Articulation(flexion, 30.0)).min() > 0.1, flexion

    class PastTheLimit:  # bypasses Articulation's validation on purpose
        flexion_deg, rotation_deg, is_rest = FLEXION_MAX_DEG + 15.0, 0.0, False

    assert ELBOW.fold_margin(p, PastTheLimit).min() < 0.0


def test_parts_are_split_at_the_elbow_station():
    p = np.array([[-0.1, 0, 0.03], [-1e-6, 0, 0.03], [0.0, 0, 0.03], [0.1, 0, 0.03]])
    assert ELBOW.part(p).tolist() == [UPPER_ARM, UPPER_ARM, FOREARM, FOREARM]


@pytest.mark.parametrize("kwargs, name", [
    (dict(flexion_deg=-5.0), "flexion_deg"), (dict(flexion_deg=FLEXION_MAX_DEG + 1), "flexion_deg"),
    (dict(flexion_deg=float("nan")), "flexion_deg"), (dict(rotation_deg=95.0), "rotation_deg"),
])
def test_an_articulation_outside_the_range_names_the_valid_one(kwargs, name):
    with pytest.raises(ValueError, match=rf"{name} must be in \["):
        Articulation(**kwargs)


def test_the_ct_is_split_into_its_parts_at_the_elbow():
    from russ_sim.phantom.articulation import part_volume
    from russ_sim.phantom.files import load_ct

    ct = load_ct()
    parts = part_volume(ct.labels, ct.origin, ct.spacing, 0.0)
    x = ct.origin[0] + ct.spacing * np.arange(ct.labels.shape[0])
    tissue = (ct.labels > 0) & (ct.labels < 7)
    assert np.array_equal(parts >= 0, tissue)  # every tissue voxel in a part, no air or board
    assert (parts[x < 0] != FOREARM).all() and (parts[x >= 0] != UPPER_ARM).all()
    # the artery runs through both: its blood voxels on either side of the elbow
    blood = ct.labels == 6
    assert (parts[blood] == UPPER_ARM).any() and (parts[blood] == FOREARM).any()
