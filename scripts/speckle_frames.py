"""B-mode-like test frames for confidence-map tests and timings (no twin B-mode needed)."""

import numpy as np
from scipy.ndimage import gaussian_filter


def speckle_image(shape=(550, 375), seed=0, shadow_cols=0, shadow_side="left", lumen=None):
    """B-mode-like test image: Rayleigh speckle, attenuation, optional lumen, and an optional
    lateral shadow as an uncoupled face gives it: a bright face–air reverberation band just
    under the face, nothing below."""
    rng = np.random.default_rng(seed)
    H, W = shape
    env = np.abs(rng.normal(size=shape) + 1j * rng.normal(size=shape))
    env = np.sqrt(gaussian_filter(env**2, (1.5, 1.0)))
    img = env * np.exp(-2.0 * np.arange(H)[:, None] / H)
    if shadow_cols:
        sl = slice(0, shadow_cols) if shadow_side == "left" else slice(W - shadow_cols, W)
        band = max(3, H // 40)
        img[:band, sl] = img.max()
        img[band:, sl] *= 1e-3
    if lumen is not None:
        yy, xx = np.mgrid[0:H, 0:W]
        (cy, cx), r = lumen
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < r**2] *= 0.05
    db = 20 * np.log10(img / img.max() + 1e-6)
    return np.clip(255 * (db + 50) / 50, 0, 255).astype(np.uint8)
