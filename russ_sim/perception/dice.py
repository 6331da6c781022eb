"""Dice coefficient of two masks (paper Eq. 6)."""

from __future__ import annotations

import numpy as np


def dice(mask_a: np.ndarray, mask_b: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Eq. 6: C_d = 2|A ∩ B| / (|A| + |B|), over the pixels where `valid` is True (all by
    default). Two empty masks agree perfectly (1.0). Masks are cast to bool."""
    a = np.asarray(mask_a, dtype=bool)
    b = np.asarray(mask_b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"masks must have the same shape, got {a.shape} and {b.shape}")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != a.shape:
            raise ValueError(f"valid must have the masks' shape {a.shape}, got {valid.shape}")
        a = a & valid
        b = b & valid
    total = int(np.count_nonzero(a)) + int(np.count_nonzero(b))
    if total == 0:
        return 1.0
    return 2.0 * int(np.count_nonzero(a & b)) / total
