"""Numeric precision of network inference: bfloat16 where the CPU has matrix tiles for it.

On CPUs with AMX tiles (Intel Sapphire Rapids and later) oneDNN runs bfloat16
convolutions on them: the UNet-VGG16 arm net takes 7.4 ms per frame in bf16 against
17.2 ms in fp32 on one core of this project's machines (same masks: Dice 0.9998 between
the two on a twin frame). Without the tiles bf16 is emulated and no faster, so "auto"
keeps fp32 there. Accuracy in bf16 is measured, not assumed: see MODEL_CARD.md.
"""

from __future__ import annotations

import torch

PRECISIONS = ("auto", "fp32", "bf16")


def amx_available() -> bool:
    """True if torch reports AMX tile support on this CPU (oneDNN's fast bf16 path)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)  # torch's own CPU-feature probe (2.x)
    return bool(probe()) if callable(probe) else False


def inference_dtype(precision: str = "auto") -> torch.dtype:
    """The dtype nets run in for `precision` ∈ PRECISIONS ("auto": bf16 with AMX, else fp32)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        return torch.bfloat16 if amx_available() else torch.float32
    return torch.bfloat16 if precision == "bf16" else torch.float32
