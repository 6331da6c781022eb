"""Numeric precision of network inference: bfloat16 where the CPU has matrix tiles for it.

On CPUs with AMX tiles (Intel Sapphire Rapids and later) oneDNN runs bfloat16
convolutions on them: the UNet-VGG16 arm net takes 7.4 ms per frame in bf16 against
17.2 ms in fp32 on one core of this project's machines (same masks: Dice 0.9998 between
the two on a twin frame). Without the tiles bf16 is emulated and no faster, so "auto"
keeps fp32 there. Accuracy in bf16 is measured, not assumed: see MODEL_CARD.md.

`FrozenNet` runs a bf16 net as a traced graph, frozen and optimised for inference
(torch.jit.optimize_for_inference: weights folded in as constants, no module dispatch per
layer; the profile still shows each convolution and ReLU as its own op): the arm
segmenter's masks take 8.7 ms instead of 9.7 ms per frame, with logits
identical to the eager net's bit for bit (measured on twin frames; tests/test_perception.py).
In fp32 the same passes are slower here (31 ms against 22 ms), so fp32 nets run eager.
"""

from __future__ import annotations

import warnings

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


class FrozenNet:
    """`net` (eval mode, already in `dtype`) for inference: in bf16 a traced, frozen graph
    per input shape (see the module doc), made on the first call with that shape; in fp32
    the eager net. Call it as the net. `max_shapes` bounds the graphs kept (each takes
    ~1 s to make): past it, new shapes run eager."""

    def __init__(self, net: torch.nn.Module, dtype: torch.dtype, max_shapes: int = 4) -> None:
        self.net = net
        self.frozen = dtype == torch.bfloat16
        self.max_shapes = int(max_shapes)
        self._graphs: dict[tuple, torch.jit.ScriptModule] = {}

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if not self.frozen:
            return self.net(x)
        key = (tuple(x.shape), x.dtype, x.is_contiguous(memory_format=torch.channels_last))
        graph = self._graphs.get(key)
        if graph is None:
            if len(self._graphs) >= self.max_shapes:
                return self.net(x)
            with torch.inference_mode(), warnings.catch_warnings():
                # the trace records the forward's shape check as a constant: true for this shape
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                # torch.jit is deprecated in favour of torch.compile, which takes ~30 s per
                # shape here (measured): the pinned torch still has it
                warnings.simplefilter("ignore", DeprecationWarning)
                graph = self._graphs[key] = torch.jit.optimize_for_inference(torch.jit.trace(self.net, x))
        return graph(x)
