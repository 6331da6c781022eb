"""Compounding and stitching against known transforms and a known vessel line."""

import numpy as np
import pytest

from russ_sim.compounding import (
    TrackedFrame,
    compound,
    fine_adjustment,
    junction_gap,
    offsets_from_centerline,
    pixel_to_probe,
    registration_poses,
    vessel_points,
    write_nrrd,
)
from russ_sim.sensors.ultrasound import UltrasoundConfig
from russ_sim.transforms import invert, make_transform

CFG = UltrasoundConfig()


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _probe_down(x, y=0.0, z=0.0):
    """Probe at (x, y, z) in {b}, beam (z_p) pointing down, aperture (y_p) along y_b."""
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x_p = x_b, y_p = −y_b, z_p = −z_b
    return make_transform(R, np.array([x, y, z]))


def test_eq2_pixel_corners():
    top_left = pixel_to_probe(0, 0, CFG)
    bottom_right = pixel_to_probe(CFG.width, CFG.height, CFG)
    assert np.allclose(top_left, [0, CFG.aperture / 2, CFG.eps0])
    assert np.allclose(bottom_right, [0, -CFG.aperture / 2, CFG.depth + CFG.eps0])


def test_compound_puts_a_pixel_at_its_voxel(tmp_path):
    img = np.zeros((CFG.height, CFG.width), np.uint8)
    img[190:210, 90:110] = 255  # a 2 × 2 mm bright "vessel" around pixel (100, 200)
    T = _probe_down(0.3, 0.1, 0.05)
    vol = compound([TrackedFrame(0.0, img, img > 0, T, 0)], np.eye(4), spacing=0.0005)
    expected = T[:3, :3] @ pixel_to_probe(99.5, 199.5, CFG) + T[:3, 3]
    ijk = np.argwhere(vol.vessel > 0)
    centre = vol.origin + ijk.mean(axis=0) * vol.spacing
    assert np.allclose(centre, expected, atol=0.0003)
    assert 12 <= len(ijk) <= 30  # ~2 × 2 mm in 0.5 mm voxels, one voxel thick
    assert np.all(vol.intensity[tuple(ijk.T)] > 127)  # majority-vessel voxels are majority bright
    a, b = write_nrrd(vol, tmp_path / "vol.nrrd")
    assert a.exists() and b.exists() and not list(tmp_path.glob("*.tmp"))


def _centroid_px(T_base_probe, vessel_point_base):
    """Pixel (u, v) where a vessel point lands in the image of a probe pose (Eq. 2 inverted)."""
    p = invert(T_base_probe)[:3, :3] @ vessel_point_base + invert(T_base_probe)[:3, 3]
    u = (CFG.aperture / 2 - p[1]) * CFG.width / CFG.aperture
    v = (p[2] - CFG.eps0) * CFG.height / CFG.depth
    return np.array([u, v])


def test_fine_adjustment_removes_the_in_plane_junction_gap():
    # The true vessel after the move: a line along x_b, 15 mm below the skin plane z = 0.
    vessel_after = lambda x: np.array([x, 0.0, -0.015])  # noqa: E731
    T_mc_true = make_transform(_rot_z(np.radians(30)), np.array([0.05, -0.04, 0.0]))
    # Registration error: 2 mm sideways in the image plane, 1 mm up, 0.5 deg in yaw.
    err = make_transform(_rot_z(np.radians(0.5)), np.array([0.0, 0.002, 0.001]))
    T_mc_est = err @ T_mc_true
    # First sweep: probe poses before the move above the (moved-back) vessel.
    xs_before = np.linspace(-0.10, 0.0, 21)
    T_before = [invert(T_mc_true) @ _probe_down(x) for x in xs_before]
    cents_before = [_centroid_px(T, invert(T_mc_true)[:3, :3] @ vessel_after(x) + invert(T_mc_true)[:3, 3])
                    for T, x in zip(T_before, xs_before)]
    # The robot resumes at the ESTIMATED break point and sweeps on from there.
    T_resume = T_mc_est @ T_before[-1]
    T_after = [T_resume @ make_transform(np.eye(3), np.array([dx, 0.0, 0.0])) for dx in np.linspace(0, 0.1, 21)]
    cents_after = []
    for T in T_after:  # where the vessel really shows in those frames
        x_line = T[0, 3]
        cents_after.append(_centroid_px(T, vessel_after(x_line)))
    line = np.array([vessel_after(x) for x in np.linspace(-0.3, 0.3, 6001)])

    def gap(T_first):
        before = offsets_from_centerline(vessel_points(T_first, cents_before, CFG), line)
        after = offsets_from_centerline(vessel_points(T_after, cents_after, CFG), line)
        return junction_gap(before[-5:], after[:5])

    gap_none = gap(T_before)  # moved vessel not compensated
    gap_reg = gap(registration_poses(T_before, T_mc_est))
    gap_fine = gap(fine_adjustment(T_before, T_mc_est, T_before[-1], T_after[0], cents_before[-1], cents_after[0], CFG))
    assert gap_none > 0.03
    assert 0.0015 < gap_reg < 0.004  # the registration error, seen across the vessel
    assert gap_fine < 0.3 * gap_reg
    # With the true transform there is nothing to fix.
    assert gap(registration_poses(T_before, T_mc_true)) < 1e-4  # the centerline is sampled every 0.1 mm


def test_compound_refuses_empty_input():
    with pytest.raises(ValueError, match="at least one"):
        compound([], np.eye(4))


def test_strided_vessel_mask_matches_the_full_mask_thinned():
    """The tracked frames' mask (logits sampled at block centres) against the full-resolution
    mask thinned the old way: same blob, centroid within the half-pixel the sampling moved,
    and on the true lumen."""
    from russ_sim.compounding.frames import vessel_centroid_px
    from russ_sim.perception import load_vessel_segmenter
    from russ_sim.training.bmode_sweeps import BModeSweepRenderer

    seg = load_vessel_segmenter()
    frames = [f for f in BModeSweepRenderer(((21, 60.0),)).sweep(np.random.default_rng(31), 4)
              if f.vessel_mask.sum() >= 200]
    assert frames
    for f in frames:
        thin = np.asarray(seg(f.image), bool)[::2, ::2]
        strided = seg.mask(f.image, 2)
        assert strided.shape == thin.shape == (275, 188)
        inter = np.logical_and(thin, strided).sum()
        assert 2 * inter / (thin.sum() + strided.sum()) > 0.95
        c_new, c_true = vessel_centroid_px(strided, 2), vessel_centroid_px(f.vessel_mask, 1)
        assert np.abs(c_new - vessel_centroid_px(thin, 2)).max() < 1.5
        assert np.hypot(*(c_new - c_true)) < 5.0  # 0.5 mm
    with pytest.raises(ValueError, match="stride"):
        seg.mask(frames[0].image, 0)


def test_batched_vessel_masks_equal_the_one_at_a_time_masks():
    """The policy makes the tracked frames' vessel masks after the scan, in batches: the
    same masks as one call per frame, at both strides; a batch of mixed shapes is refused."""
    from russ_sim.perception import load_vessel_segmenter
    from russ_sim.training.bmode_sweeps import BModeSweepRenderer

    seg = load_vessel_segmenter()
    images = [f.image for f in BModeSweepRenderer(((21, 60.0),)).sweep(np.random.default_rng(32), 5)]
    assert any(seg.mask(im, 2).any() for im in images)  # the lumen is in some of them
    for stride in (1, 2):
        single = [seg.mask(im, stride) for im in images]
        batched = seg.masks(images, stride, batch=3)  # a full batch and a partial one
        assert len(batched) == len(images)
        for a, b in zip(single, batched):
            assert a.shape == b.shape and np.array_equal(a, b)
    with pytest.raises(ValueError, match="share a shape"):
        seg.masks([images[0], images[0][:, :-1]])
    with pytest.raises(ValueError, match="batch"):
        seg.masks(images, 2, batch=0)
