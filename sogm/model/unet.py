"""The 2D U-Net over the projected grid: 3 levels of bottleneck ResNet blocks, bilinear upsampling + concat."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

NORMS = ("batch", "group", "none")


def conv_bn(c_in: int, c_out: int, k: int = 1, stride: int = 1, bn_momentum: float = 0.02,
            act: bool = True, norm: str = "batch") -> nn.Sequential:
    """Conv2d -> normalisation -> LeakyReLU(0.1) (without the activation if act=False).

    norm: "batch" (the original's BatchNorm2d), "group" (GroupNorm, up to 8 groups: no running statistics, so
    train and eval outputs agree at any batch size) or "none" (a conv with bias).
    """
    if norm not in NORMS:
        raise ValueError(f"unknown norm {norm!r} (have: {', '.join(NORMS)})")
    layers = [nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2, bias=norm == "none")]
    if norm == "batch":
        layers.append(nn.BatchNorm2d(c_out, momentum=bn_momentum))
    elif norm == "group":
        layers.append(nn.GroupNorm(math.gcd(c_out, 8), c_out))
    if act:
        layers.append(nn.LeakyReLU(0.1))
    return nn.Sequential(*layers)


class ResNetBlock2D(nn.Module):
    """Bottleneck residual block: 1x1 reduce -> 3x3 -> 1x1 expand, plus a (projected) shortcut.

    (B, c_in, H, W) -> (B, c_out, H', W'), H' = ceil(H / stride).
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1, ratio: int = 4, bn_momentum: float = 0.02,
                 norm: str = "batch"):
        super().__init__()
        mid = max(c_out // ratio, 4)
        kw = dict(bn_momentum=bn_momentum, norm=norm)
        self.reduce = conv_bn(c_in, mid, 1, **kw)
        self.conv = conv_bn(mid, mid, 3, stride=stride, **kw)
        self.expand = conv_bn(mid, c_out, 1, act=False, **kw)
        self.shortcut = (nn.Identity() if c_in == c_out and stride == 1
                         else conv_bn(c_in, c_out, 1, stride=stride, act=False, **kw))
        self.act = nn.LeakyReLU(0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.expand(self.conv(self.reduce(x))) + self.shortcut(x))


def resnet_stack(c_in: int, c_out: int, n: int, stride: int = 1, ratio: int = 4,
                 bn_momentum: float = 0.02, norm: str = "batch") -> nn.Sequential:
    """n ResNet blocks; the first changes width (and resolution, with stride 2)."""
    blocks = [ResNetBlock2D(c_in, c_out, stride, ratio, bn_momentum, norm)]
    blocks += [ResNetBlock2D(c_out, c_out, 1, ratio, bn_momentum, norm) for _ in range(n - 1)]
    return nn.Sequential(*blocks)


class UNet2D(nn.Module):
    """(B, c_in, H, W) -> (B, channels[0], H, W). Works for odd H, W (95 -> 48 -> 24 -> 48 -> 95)."""

    def __init__(self, c_in: int, channels: tuple[int, ...] = (128, 256, 512), blocks: int = 2, ratio: int = 4,
                 bn_momentum: float = 0.02, norm: str = "batch"):
        super().__init__()
        self.down = nn.ModuleList()
        prev = c_in
        kw = dict(ratio=ratio, bn_momentum=bn_momentum, norm=norm)
        for level, c in enumerate(channels):
            self.down.append(resnet_stack(prev, c, blocks, stride=1 if level == 0 else 2, **kw))
            prev = c
        # decoder: upsample the coarser level, concat the skip, fuse back to the skip's width
        self.up = nn.ModuleList(resnet_stack(channels[i + 1] + channels[i], channels[i], blocks, **kw)
                                for i in reversed(range(len(channels) - 1)))
        self.out_channels = channels[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        x = skips.pop()
        for stage in self.up:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip], dim=1))
        return x


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every BatchNorm2d that follows a Conv2d in a conv_bn block into the conv (eval-mode inference only).

    Saves one pass over every feature map; the outputs agree with the unfolded eval-mode module to float rounding.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for m in module.modules():
        if isinstance(m, nn.Sequential) and len(m) >= 2 and isinstance(m[0], nn.Conv2d) \
                and isinstance(m[1], nn.BatchNorm2d):
            m[0] = fuse_conv_bn_eval(m[0].eval(), m[1].eval())
            m[1] = nn.Identity()
    return module
