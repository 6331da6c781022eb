"""UNet with a VGG16 (configuration D) encoder, the paper's arm segmenter (Sec. III-C).

Encoder: the 13 3×3 convolutions of VGG16-D in five stages (2, 2, 3, 3, 3 convs with
64, 128, 256, 512, 512 channels), each stage but the first entered through a 2×2 max
pool; a centre block (two 3×3 convs) after the fifth pool at 1/32 of the input.
Decoder: symmetric, one block per encoder stage, ×2 nearest upsampling, concatenation
with the stage's output (skip connection, the full-resolution one included: the arm is
thin in the camera image and its edge needs the 1/1 features), two 3×3 convs.
Head: 1×1 conv to one logit per class and pixel (default two: the arm, and the robot,
whose mask lets the motion trigger ignore what the robot occludes).

`out_scale` > 1 (off by default and in the shipped nets): the logits come at `out_scale`
× the input size — the head's logits upsampled bilinearly plus a sub-pixel correction, a
1×1 conv to `out_scale`² logits per class and pixel, pixel-shuffled (Shi et al. 2016).
The correction starts at zero, so a net fine-tuned from one without it starts from the
same output. Trained on full-resolution labels it did not help the forearm net (zeroing
the trained correction gave the same validation Dice; MODEL_CARD.md).

`width` multiplies every channel count (1.0 = the paper's network, 23–30 M parameters;
the CPU default is slimmer). Batch norm after every conv (VGG16-BN), which lets the
net train from scratch on a few thousand renders. Input sides must be multiples of 32.
"""

from __future__ import annotations

import torch
from torch import nn

VGG16_D_STAGES: tuple[tuple[int, int], ...] = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))  # (channels, convs)


def _conv_bn_relu(c_in: int, c_out: int, norm: str = "batch", groups: int = 8) -> list[nn.Module]:
    norm_layer: nn.Module
    if norm == "batch":
        norm_layer = nn.BatchNorm2d(c_out)
    elif norm == "group":
        norm_layer = nn.GroupNorm(min(groups, c_out), c_out)
    else:
        raise ValueError(f"norm must be 'batch' or 'group', got {norm!r}")
    return [nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), norm_layer, nn.ReLU(inplace=True)]


def scaled_channels(width: float) -> list[int]:
    """Channels of the five VGG16-D stages at width multiplier `width` (≥ 4 each)."""
    if not (0 < width <= 1.0):
        raise ValueError(f"width multiplier must be in (0, 1], got {width!r}")
    return [max(4, int(round(c * width))) for c, _ in VGG16_D_STAGES]


class UNetVGG16(nn.Module):
    """x: (N, 3, H, W) float, centred (pixel/255 − 0.5) → (N, n_classes, s·H, s·W) logits (s = out_scale)."""

    def __init__(self, width: float = 1.0, n_classes: int = 2, in_channels: int = 3, out_scale: int = 1) -> None:
        super().__init__()
        if n_classes < 1:
            raise ValueError(f"n_classes must be >= 1, got {n_classes}")
        if int(out_scale) != out_scale or out_scale < 1:
            raise ValueError(f"out_scale must be a positive integer, got {out_scale!r}")
        self.width = float(width)
        self.out_scale = int(out_scale)
        chans = scaled_channels(width)
        self.encoder = nn.ModuleList()
        c_prev = in_channels
        for (_, n_convs), c in zip(VGG16_D_STAGES, chans):
            layers: list[nn.Module] = []
            for k in range(n_convs):
                layers += _conv_bn_relu(c_prev if k == 0 else c, c)
            self.encoder.append(nn.Sequential(*layers))
            c_prev = c
        self.pool = nn.MaxPool2d(2)
        self.center = nn.Sequential(*_conv_bn_relu(chans[-1], chans[-1]), *_conv_bn_relu(chans[-1], chans[-1]))
        self.decoder = nn.ModuleList()
        c_up = chans[-1]
        for c_skip in reversed(chans):
            self.decoder.append(nn.Sequential(*_conv_bn_relu(c_up + c_skip, c_skip), *_conv_bn_relu(c_skip, c_skip)))
            c_up = c_skip
        self.head = nn.Conv2d(chans[0], n_classes, 1)
        if self.out_scale > 1:
            self.head_sub = nn.Conv2d(chans[0], n_classes * self.out_scale ** 2, 1)
            nn.init.zeros_(self.head_sub.weight)
            nn.init.zeros_(self.head_sub.bias)

    def init_head_bias(self, prior: list[float]) -> None:
        """Start each class at its pixel prior (logit log(π/(1−π)), Lin et al. 2017): the
        arm covers ~1.5 % of a frame, and from 0.5 the sigmoid-MSE needs thousands of Adam
        steps just to learn that most pixels are background."""
        p = torch.as_tensor(prior, dtype=torch.float32).clamp(1e-4, 1 - 1e-4)
        with torch.no_grad():
            self.head.bias.copy_(torch.log(p / (1 - p)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] % 32 or x.shape[-2] % 32:
            raise ValueError(f"input height and width must be multiples of 32, got {tuple(x.shape[-2:])}")
        skips = []
        for k, stage in enumerate(self.encoder):
            x = stage(x if k == 0 else self.pool(x))
            skips.append(x)
        x = self.center(self.pool(x))
        for block, skip in zip(self.decoder, reversed(skips)):
            x = nn.functional.interpolate(x, scale_factor=2.0, mode="nearest")
            x = block(torch.cat([x, skip], dim=1))
        if self.out_scale == 1:
            return self.head(x)
        s = self.out_scale
        coarse = nn.functional.interpolate(self.head(x), scale_factor=float(s), mode="bilinear", align_corners=False)
        return coarse + nn.functional.pixel_shuffle(self.head_sub(x), s)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def fuse_for_inference(model: nn.Module) -> nn.Module:
    """Fold every Conv2d → BatchNorm2d pair into one conv (eval mode, in place) and switch
    to channels-last memory: together ~2× faster on a CPU, same outputs to rounding."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model.eval()
    for module in model.modules():
        if isinstance(module, nn.Sequential):
            layers = list(module)
            for i in range(len(layers) - 1):
                if isinstance(layers[i], nn.Conv2d) and isinstance(layers[i + 1], nn.BatchNorm2d):
                    module[i] = fuse_conv_bn_eval(layers[i], layers[i + 1])
                    module[i + 1] = nn.Identity()
    return model.to(memory_format=torch.channels_last)
