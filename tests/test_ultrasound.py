"""Synthetic B-mode: the lumen where the ground truth says, Rayleigh speckle, determinism,
contact shadows from tilting, and bad input."""

import warnings

import mujoco
import numpy as np
import pytest
from scipy.ndimage import label, median_filter

from russ_sim.control.scenarios import approach
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.control import ControlLoop, Target
from russ_sim.phantom import ArmPhantom
from russ_sim.sensors.confidence import confidence_map, correction_angle
from russ_sim.sensors.ultrasound import UltrasoundConfig, UltrasoundProbe

PH = ArmPhantom()
X_STATION = -0.12  # phantom x of the pressing station (upper arm, no bone right under the face)


def _press(m, d, x=X_STATION, tilt_deg=0.0, force=5.0):
    """Press the probe on the skin above the artery, optionally tilted in-plane (about x_p)."""
    R, p = phantom_pose(m, d)
    centre = PH.artery_centerline(np.array([x]))[0]
    q = probe_down_quat(R)
    if tilt_deg:
        qx = np.array([np.cos(np.radians(tilt_deg) / 2), np.sin(np.radians(tilt_deg) / 2), 0, 0])
        out = np.empty(4)
        mujoco.mju_mulQuat(out, q, qx)  # R_p · R_x(tilt)
        q = out
    loop = ControlLoop(m, d)
    point = skin_point(PH, R, p, x, centre[1])
    approach(loop, point, q, force)
    loop.step(Target(point, q, force), n_control=100)
    return centre


@pytest.fixture(scope="module")
def pressed():
    from russ_sim.scene import build_model, reset_to_home

    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    _press(m, d)
    return m, d


def test_lumen_is_a_dark_disk_of_the_true_radius(pressed):
    m, d = pressed
    f = UltrasoundProbe(m).render(d)
    assert f.coupled.mean() > 0.9
    assert f.vessel_mask.sum() > 500
    rows, cols = np.nonzero(f.vessel_mask)
    cy, cx = int(rows.mean()), int(cols.mean())
    smooth = median_filter(f.image, size=5).astype(float)
    tissue_level = np.median(smooth[max(cy - 80, 0):cy + 80, :])
    # Edge at half the tissue's echo amplitude (−6 dB), the usual FWHM convention.
    dark, _ = label(smooth < tissue_level - 6.0 * 255.0 / UltrasoundConfig().dynamic_range)
    blob = dark == dark[cy, cx]
    assert dark[cy, cx] > 0
    r_image = np.sqrt(blob.sum() / np.pi) * 1e-4  # 0.1 mm per pixel
    r_mask = np.sqrt(f.vessel_mask.sum() / np.pi) * 1e-4
    r_true = float(PH.artery_radius(X_STATION))
    assert abs(r_image - r_mask) < 3e-4, (r_image, r_mask)
    # The mask is the true lumen, squeezed a little by the 5 N compression near the face.
    assert r_mask == pytest.approx(r_true, rel=0.05)
    # ...and the dark disk is where the ground-truth mask is.
    assert np.mean(f.vessel_mask[blob]) > 0.8


def test_speckle_is_near_rayleigh_in_homogeneous_tissue(pressed):
    m, d = pressed
    cfg = UltrasoundConfig()
    f = UltrasoundProbe(m, cfg).render(d)
    rows, cols = np.nonzero(f.vessel_mask)
    # Muscle beside the vessel, below the fat: no interface inside the box.
    region = f.image[rows.min():rows.max(), 20:cols.min() - 20].astype(float)
    assert region.size > 3000
    assert np.mean((region == 0) | (region == 255)) < 0.01  # hardly clipped by the display
    envelope = 10 ** ((region / 255.0 * cfg.dynamic_range - cfg.dynamic_range) / 20)
    envelope /= envelope.mean(axis=1, keepdims=True)  # remove the depth trend (attenuation − TGC)
    snr = envelope.mean() / envelope.std()
    assert snr == pytest.approx(1.91, rel=0.15)  # Rayleigh: sqrt(π/(4−π))


def test_same_pose_and_seed_same_image(pressed):
    m, d = pressed
    a = UltrasoundProbe(m, UltrasoundConfig(seed=3)).render(d)
    b = UltrasoundProbe(m, UltrasoundConfig(seed=3)).render(d)
    c = UltrasoundProbe(m, UltrasoundConfig(seed=4)).render(d)
    np.testing.assert_array_equal(a.image, b.image)
    assert np.mean(a.image != c.image) > 0.3


@pytest.mark.slow
# −25° rather than −20° on that side: the arm's slope there lifts only a 2.5 mm strip at
# −20°, narrower than the transmit sub-aperture's half-width (3.75 mm), and its lines fill
# in from the elements still on the skin (the confidence angle stays at the untilted −2°).
@pytest.mark.parametrize("tilt", [-25.0, 20.0])
def test_tilt_darkens_the_lifted_side_and_theta_turns_back(tilt):
    from russ_sim.scene import build_model, reset_to_home

    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    _press(m, d, tilt_deg=tilt)
    f = UltrasoundProbe(m).render(d)
    W = f.image.shape[1]
    shadow = ~f.coupled
    # R_x(+tilt) lifts the −y_p edge, which is the image's right side (Eq. 2).
    lifted = slice(W // 2, W) if tilt > 0 else slice(0, W // 2)
    pressed_side = slice(0, W // 2) if tilt > 0 else slice(W // 2, W)
    assert f.coupled[pressed_side].all()
    assert (~f.coupled[lifted]).mean() > 0.1  # a lateral shadow on the lifted side only
    # A line off the skin still hears the tissue through the elements of its apertures that
    # touch it (transmit f/2 at 15 mm: 3.75 mm either side), so the shadow fills in beside the
    # contact and is black beyond the transmit sub-aperture's reach.
    tissue = f.image[40:200, f.coupled].mean()
    assert f.image[40:, shadow].mean() < 0.5 * tissue
    dist = np.abs(np.arange(W)[:, None] - np.flatnonzero(f.coupled)[None, :]).min(axis=1)
    far = shadow & (dist > 40)
    if far.any():
        assert f.image[40:, far].mean() < 0.05 * tissue
    exact = confidence_map(f.image, method="exact")
    ang = correction_angle(exact)
    assert np.sign(ang.theta) == -np.sign(tilt)
    # On this twin frame the confidence is low under the shadow (its first 3.75 mm fill in).
    assert exact[100:300, shadow].mean() < 0.6 * exact[100:300, f.coupled].mean()


@pytest.mark.slow
def test_fast_confidence_matches_exact_on_a_twin_shadow_frame():
    from russ_sim.scene import build_model, reset_to_home

    m = build_model()
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    _press(m, d, tilt_deg=20.0)
    image = UltrasoundProbe(m).render(d).image
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the fast path itself must converge, no exact fallback
        fast = confidence_map(image, method="fast")
    diff = np.abs(fast - confidence_map(image, method="exact"))
    assert diff.mean() < 0.01 and diff.max() < 0.05, (diff.mean(), diff.max())


def test_probe_far_from_skin_gives_a_black_image(scene):
    m, d = scene  # home pose: the probe hangs ~10 cm above the arm
    f = UltrasoundProbe(m).render(d)
    assert not f.coupled.any() and not f.vessel_mask.any()
    assert f.image[40:].max() == 0  # below the face–air reverberation: nothing


def test_nan_pose_and_bad_resolution_raise(scene):
    m, d = scene
    d.site_xpos[m.site("probe").id] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        UltrasoundProbe(m).render(d)
    for w, h in [(0, 550), (375, -1)]:
        with pytest.raises(ValueError, match="resolution"):
            UltrasoundConfig(width=w, height=h)
