"""U-Net with group normalisation for the vessel in B-mode frames (paper Sec. III-C, Eq. 9).

The paper swaps batch norm for group norm (Wu & He 2018), which does not depend on the
batch size. `depth` levels of two 3×3 conv–GroupNorm–ReLU blocks, channels `base`·2^k,
2×2 max pooling down, ×2 nearest upsampling + skip concatenation up, 1×1 head to one
logit per pixel. Input: (N, 1, H, W) centred grey levels (pixel/255 − 0.5), sides
multiples of 2^depth.
"""

from __future__ import annotations

import torch
from torch import nn

from russ_sim.perception.unet_vgg16 import _conv_bn_relu


class BModeUNet(nn.Module):
    def __init__(self, base: int = 16, depth: int = 4, groups: int = 8) -> None:
        super().__init__()
        if base < 4 or depth < 1:
            raise ValueError(f"base must be >= 4 and depth >= 1, got base={base}, depth={depth}")
        self.depth = depth
        chans = [base * 2**k for k in range(depth + 1)]
        self.down = nn.ModuleList()
        c_prev = 1
        for c in chans:
            self.down.append(nn.Sequential(*_conv_bn_relu(c_prev, c, "group", groups),
                                           *_conv_bn_relu(c, c, "group", groups)))
            c_prev = c
        self.up = nn.ModuleList()
        for c_skip in reversed(chans[:-1]):
            self.up.append(nn.Sequential(*_conv_bn_relu(c_prev + c_skip, c_skip, "group", groups),
                                         *_conv_bn_relu(c_skip, c_skip, "group", groups)))
            c_prev = c_skip
        self.pool = nn.MaxPool2d(2)
        self.head = nn.Conv2d(chans[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = 2**self.depth
        if x.shape[-1] % m or x.shape[-2] % m:
            raise ValueError(f"input height and width must be multiples of {m}, got {tuple(x.shape[-2:])}")
        skips = []
        for k, block in enumerate(self.down):
            x = block(x if k == 0 else self.pool(x))
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = nn.functional.interpolate(x, scale_factor=2.0, mode="nearest")
            x = block(torch.cat([x, skip], dim=1))
        return self.head(x)
