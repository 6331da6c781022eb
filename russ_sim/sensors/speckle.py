"""Speckle size of a B-mode region: the full width at half maximum of its intensity
autocovariance, along the beam (axial) and across it (lateral).

For fully developed speckle the intensity autocovariance is |R_h|², R_h the autocorrelation
of the system's amplitude point-spread function (Wagner et al., "Statistics of speckle in
ultrasound B-scans", IEEE Trans. Sonics Ultrason. 30(3):156-163, 1983). For a Gaussian
amplitude PSF, |R_h|² is a Gaussian of the PSF's own amplitude FWHM, so the figure reads
directly as the imaging system's resolution. The twin's B-mode and a physics reference
(PyMUST's SIMUS) are measured with the same function.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.ndimage import gaussian_filter

TREND_SMOOTH_M = 0.002  # σ of the depth trend's smoothing: several speckles long


class SpeckleSize(NamedTuple):
    axial: float  # m, FWHM of the intensity autocovariance along the beam
    lateral: float  # m, across the beam


def envelope_from_bmode(image: np.ndarray, dynamic_range: float) -> np.ndarray:
    """The linear envelope (peak 1) of a log-compressed B-mode image (grey level 0–255 over
    `dynamic_range` dB)."""
    if not dynamic_range > 0:
        raise ValueError(f"dynamic_range must be > 0 dB, got {dynamic_range!r}")
    g = np.asarray(image, dtype=float)
    return 10.0 ** ((g / 255.0 - 1.0) * dynamic_range / 20.0)


def _half_width(profile: np.ndarray) -> float:
    """Lag (samples, linearly interpolated) where a normalised autocovariance first falls to 0.5."""
    below = np.nonzero(profile <= 0.5)[0]
    if len(below) == 0:
        raise ValueError("the autocovariance never falls to half: the region is smaller than a speckle")
    k = int(below[0])
    a, b = profile[k - 1], profile[k]
    return k - 1 + (a - 0.5) / (a - b)


def speckle_size(envelope: np.ndarray, spacing: tuple[float, float]) -> SpeckleSize:
    """Speckle FWHM of a (rows = depth, columns = lateral) region of linear envelope samples
    `spacing` = (axial, lateral) metres apart. The intensity is divided by its smooth trend
    first, so a level that changes over the region does not widen the figures."""
    env = np.asarray(envelope, dtype=float)
    if env.ndim != 2 or min(env.shape) < 8:
        raise ValueError(f"envelope must be a 2-D region of at least 8 × 8 samples, got shape {env.shape}")
    if not all(s > 0 for s in spacing):
        raise ValueError(f"spacing must be two lengths > 0 m, got {spacing!r}")
    intensity = env**2
    # the level's trend, smoothed over TREND_SMOOTH_M along both axes (attenuation against the
    # gain in depth; across the beam, enhancement under a lumen or the aperture's edge):
    # dividing each row by its own mean would also remove the speckle's own row-to-row
    # fluctuation and narrow the lateral figure
    trend = gaussian_filter(intensity, (TREND_SMOOTH_M / spacing[0], TREND_SMOOTH_M / spacing[1]), mode="nearest")
    intensity = intensity / trend
    x = intensity - intensity.mean()
    H, W = x.shape
    shape = (2 * H, 2 * W)  # zero-padded: the linear, not the circular, autocovariance
    acov = np.fft.irfft2(np.abs(np.fft.rfft2(x, shape)) ** 2, shape)[:H, :W]
    counts = np.fft.irfft2(np.abs(np.fft.rfft2(np.ones_like(x), shape)) ** 2, shape)[:H, :W]
    acov = acov / np.maximum(counts, 1.0)  # unbiased: the mean over the overlapping samples
    if not acov[0, 0] > 0:
        raise ValueError("the region's intensity does not vary: no speckle to measure")
    acov = acov / acov[0, 0]
    return SpeckleSize(2.0 * _half_width(acov[:, 0]) * spacing[0], 2.0 * _half_width(acov[0, :]) * spacing[1])


def uniform_columns(labels: np.ndarray, label: int, rows: slice) -> slice:
    """The longest run of image columns whose pixels in `rows` all carry `label` (a
    rectangle of one tissue, for speckle_size); an empty slice if there is none."""
    block = np.asarray(labels)[rows]
    ok = np.all(block == label, axis=0).astype(np.int8)
    if not ok.any():
        return slice(0, 0)
    edges = np.diff(np.concatenate([[0], ok, [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    return slice(int(starts[k]), int(ends[k]))
