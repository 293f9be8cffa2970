"""KP-FCNN building blocks. Each block knows its pyramid layer and reads its geometry from the Pyramid.

forward(x, pyramid) -> features of the block's output layer; x are features of its input layer.
"""

from __future__ import annotations

import torch
from torch import nn

from sogm.model.kpconv.ops import DeformableKPConv, KPConv, max_pool, nearest_upsample
from sogm.model.kpconv.pyramid import Pyramid

LEAKY_SLOPE = 0.1


def leaky_relu() -> nn.Module:
    """LeakyReLU(0.1) in place: every input here is a fresh normalisation or sum output whose backward does not
    read it, and at layer 0 an (N, 128) copy fewer per activation took the default fwd+bwd 2 % faster."""
    return nn.LeakyReLU(LEAKY_SLOPE, inplace=True)


class Norm(nn.Module):
    """BatchNorm over the points of a stacked batch (N, C), or a plain bias when use_bn is False."""

    def __init__(self, channels: int, use_bn: bool = True, bn_momentum: float = 0.02):
        super().__init__()
        self.norm = nn.BatchNorm1d(channels, momentum=bn_momentum) if use_bn else None
        self.bias = None if use_bn else nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.norm is None:
            return x.add_(self.bias)  # x: a fresh linear or conv output (as for the in-place activations)
        if x.shape[0] == 1 and self.training:  # BN cannot estimate statistics from one point
            return (x - self.norm.running_mean) * self.norm.weight + self.norm.bias
        return self.norm(x)


class UnaryBlock(nn.Module):
    """Pointwise Linear (no bias) -> Norm -> LeakyReLU(0.1) (no activation when relu=False)."""

    def __init__(self, in_channels: int, out_channels: int, use_bn: bool = True, bn_momentum: float = 0.02,
                 relu: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = Norm(out_channels, use_bn, bn_momentum)
        self.act = leaky_relu() if relu else nn.Identity()

    def forward(self, x: torch.Tensor, pyramid: Pyramid | None = None) -> torch.Tensor:
        return self.act(self.norm(self.linear(x)))


def _make_conv(in_channels, out_channels, radius, kp_extent, num_kernel_points, influence, deformable):
    cls = DeformableKPConv if deformable else KPConv
    return cls(in_channels, out_channels, radius, kp_extent, num_kernel_points, influence)


class SimpleBlock(nn.Module):
    """KPConv(in -> out) -> Norm -> LeakyReLU, on layer `layer` (the original halves out_channels at the
    call site; KPFCNN does that, this block uses what it is given)."""

    def __init__(self, in_channels: int, out_channels: int, layer: int, radius: float, kp_extent: float,
                 num_kernel_points: int = 15, influence: str = "linear", deformable: bool = False,
                 use_bn: bool = True, bn_momentum: float = 0.02):
        super().__init__()
        self.layer = layer
        self.conv = _make_conv(in_channels, out_channels, radius, kp_extent, num_kernel_points, influence, deformable)
        self.norm = Norm(out_channels, use_bn, bn_momentum)
        self.act = leaky_relu()

    def forward(self, x: torch.Tensor, pyramid: Pyramid) -> torch.Tensor:
        pts = pyramid.points[self.layer]
        return self.act(self.norm(self.conv(pts, pts, pyramid.neighbors[self.layer], x)))


class ResnetBottleneckBlock(nn.Module):
    """Bottleneck residual block: unary(in -> out/4) -> KPConv(out/4) -> unary(out/4 -> out, no relu),
    plus a shortcut (identity, or unary(in -> out) when widths differ), then LeakyReLU.

    strided=True: the KPConv and a max-pooling shortcut map layer `layer` to layer `layer` + 1."""

    def __init__(self, in_channels: int, out_channels: int, layer: int, radius: float, kp_extent: float,
                 strided: bool = False, num_kernel_points: int = 15, influence: str = "linear",
                 deformable: bool = False, use_bn: bool = True, bn_momentum: float = 0.02):
        super().__init__()
        mid = max(out_channels // 4, 1)
        self.layer, self.strided = layer, strided
        self.unary1 = UnaryBlock(in_channels, mid, use_bn, bn_momentum) if in_channels != mid else nn.Identity()
        self.conv = _make_conv(mid, mid, radius, kp_extent, num_kernel_points, influence, deformable)
        self.conv_norm = Norm(mid, use_bn, bn_momentum)
        self.unary2 = UnaryBlock(mid, out_channels, use_bn, bn_momentum, relu=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, use_bn, bn_momentum, relu=False)
                         if in_channels != out_channels else nn.Identity())
        self.act = leaky_relu()

    def forward(self, x: torch.Tensor, pyramid: Pyramid) -> torch.Tensor:
        s_pts = pyramid.points[self.layer]
        if self.strided:
            q_pts, neighbors = pyramid.points[self.layer + 1], pyramid.pools[self.layer]
        else:
            q_pts, neighbors = s_pts, pyramid.neighbors[self.layer]
        y = self.unary1(x)
        y = self.act(self.conv_norm(self.conv(q_pts, s_pts, neighbors, y)))
        y = self.unary2(y)
        skip = max_pool(x, neighbors) if self.strided else x
        return self.act(y.add_(self.shortcut(skip)))  # y: a fresh normalisation output


class NearestUpsampleBlock(nn.Module):
    """Features of layer `layer` + 1 copied onto the points of layer `layer` (nearest coarse point)."""

    def __init__(self, layer: int):
        super().__init__()
        self.layer = layer

    def forward(self, x: torch.Tensor, pyramid: Pyramid) -> torch.Tensor:
        return nearest_upsample(x, pyramid.upsamples[self.layer])


class UpsampleUnaryBlock(nn.Module):
    """Decoder step: unary(concat(nearest_upsample(x), skip)) from layer `layer` + 1 to layer `layer`.

    The linear map is split over the concatenation and the coarse half is applied before upsampling, on the
    ~3x fewer coarse points: the same function as upsample -> concat -> unary, at about half the cost."""

    def __init__(self, coarse_channels: int, skip_channels: int, out_channels: int, layer: int,
                 use_bn: bool = True, bn_momentum: float = 0.02):
        super().__init__()
        self.layer = layer
        self.coarse = nn.Linear(coarse_channels, out_channels, bias=False)
        self.skip = nn.Linear(skip_channels, out_channels, bias=False)
        self.norm = Norm(out_channels, use_bn, bn_momentum)
        self.act = leaky_relu()

    def forward(self, x: torch.Tensor, skip: torch.Tensor, pyramid: Pyramid) -> torch.Tensor:
        y = self.skip(skip).add_(nearest_upsample(self.coarse(x), pyramid.upsamples[self.layer]))
        return self.act(self.norm(y))
