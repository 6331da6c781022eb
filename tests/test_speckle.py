"""Speckle size (russ_sim/sensors/speckle.py) against known truth: complex white scatterers
imaged with a Gaussian amplitude PSF of known FWHM give speckle of that FWHM, along and
across the beam, with or without a depth trend, on a fine grid and on the B-mode's own."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from russ_sim.sensors.speckle import envelope_from_bmode, speckle_size

FWHM_TO_SIGMA = 1.0 / (2.0 * np.sqrt(2.0 * np.log(2.0)))


def _speckle(fwhm_axial, fwhm_lateral, spacing, size_m=0.02, seed=0, attenuation_m=None):
    rng = np.random.default_rng(seed)
    n = int(round(size_m / spacing))
    scatterers = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    sigma = (fwhm_axial * FWHM_TO_SIGMA / spacing, fwhm_lateral * FWHM_TO_SIGMA / spacing)
    field = gaussian_filter(scatterers.real, sigma) + 1j * gaussian_filter(scatterers.imag, sigma)
    env = np.abs(field)
    if attenuation_m is not None:
        env *= np.exp(-np.arange(n) * spacing / attenuation_m)[:, None]
    return env


@pytest.mark.parametrize("axial, lateral", [(0.3e-3, 0.6e-3), (0.6e-3, 0.3e-3), (0.16e-3, 0.36e-3)])
def test_speckle_size_is_the_psf_fwhm(axial, lateral):
    dz = 0.02e-3
    s = speckle_size(_speckle(axial, lateral, dz), (dz, dz))
    assert s.axial == pytest.approx(axial, rel=0.05) and s.lateral == pytest.approx(lateral, rel=0.05)


def test_a_depth_trend_and_the_bmode_grid_keep_the_figure():
    """On the B-mode's 0.1 mm grid, with a 9 dB/cm fall-off the gain leaves uncorrected, and
    read back from 8-bit log compression over 60 dB."""
    dz = 0.1e-3
    env = _speckle(0.3e-3, 0.6e-3, dz, seed=2, attenuation_m=0.01)
    s = speckle_size(env, (dz, dz))
    assert s.axial == pytest.approx(0.3e-3, rel=0.08) and s.lateral == pytest.approx(0.6e-3, rel=0.08)
    db = 20 * np.log10(env / env.max())
    image = np.clip(np.round(255 * (db + 60) / 60), 0, 255).astype(np.uint8)
    back = speckle_size(envelope_from_bmode(image, 60.0), (dz, dz))
    assert back.axial == pytest.approx(s.axial, rel=0.05) and back.lateral == pytest.approx(s.lateral, rel=0.05)


def test_bad_regions_are_refused():
    with pytest.raises(ValueError, match="at least 8 × 8"):
        speckle_size(np.ones((4, 40)), (1e-4, 1e-4))
    with pytest.raises(ValueError, match="spacing must be two lengths > 0"):
        speckle_size(np.ones((40, 40)) + np.random.default_rng(0).random((40, 40)), (0.0, 1e-4))
    rows = 1.0 + np.random.default_rng(1).random((40, 1))  # varies along the beam only
    with pytest.raises(ValueError, match="never falls to half"):
        speckle_size(np.tile(rows, (1, 40)), (1e-4, 1e-4))
    with pytest.raises(ValueError, match="does not vary"):
        speckle_size(np.ones((40, 40)), (1e-4, 1e-4))
    with pytest.raises(ValueError, match="dynamic_range must be > 0"):
        envelope_from_bmode(np.zeros((8, 8), np.uint8), 0.0)
