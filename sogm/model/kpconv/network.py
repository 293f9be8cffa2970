"""KP-FCNN: KPConv encoder-decoder for per-point features and segmentation logits (original defaults).

Encoder: simple block on layer 0, then (resnetb_strided + resnetb) per extra layer; widths follow the original
(the simple block gives first_features / 2, every strided step doubles). Decoder: per layer, nearest upsample,
concatenation with the encoder's skip features, unary
(computed as one UpsampleUnaryBlock). Head: unary (bias, no BN) -> linear to the classes.
"""

from __future__ import annotations

import torch
from torch import nn

from sogm.core.errors import SogmError
from sogm.model.kpconv.blocks import ResnetBottleneckBlock, SimpleBlock, UnaryBlock, UpsampleUnaryBlock
from sogm.model.kpconv.pyramid import Pyramid


class KPFCNN(nn.Module):
    """forward(features (N0, in_channels), pyramid) -> (point_features (N0, out_channels), logits (N0, num_classes)).

    Radii are in units of the layer's grid size: layer l has dl = first_dl * 2**l, conv radius conv_radius * dl and
    kernel extent kp_extent * dl; the pyramid must be built with the same num_layers, first_dl and conv_radius.
    """

    def __init__(self, in_channels: int, num_classes: int, first_features: int = 128, num_layers: int = 5,
                 first_dl: float = 0.12, conv_radius: float = 2.5, kp_extent: float = 1.2,
                 num_kernel_points: int = 15, influence: str = "linear", bn_momentum: float = 0.02,
                 deformable: bool = False):
        super().__init__()
        if num_layers < 1 or first_features < 2 or in_channels < 1 or num_classes < 1:
            raise SogmError(f"KPFCNN needs num_layers >= 1, first_features >= 2, in/out channels >= 1; got "
                            f"{num_layers}, {first_features}, {in_channels}, {num_classes}")
        self.num_layers, self.first_dl, self.conv_radius = num_layers, first_dl, conv_radius
        common = dict(num_kernel_points=num_kernel_points, influence=influence, deformable=deformable,
                      bn_momentum=bn_momentum)

        def geometry(layer):
            dl = first_dl * 2**layer
            return dict(radius=conv_radius * dl, kp_extent=kp_extent * dl)

        width = first_features
        self.encoder = nn.ModuleList([SimpleBlock(in_channels, width // 2, 0, **geometry(0), **common)])
        channels, skip_channels = width // 2, []
        for layer in range(num_layers - 1):
            skip_channels.append(channels)
            self.encoder.append(ResnetBottleneckBlock(channels, width, layer, strided=True, **geometry(layer),
                                                      **common))
            width *= 2
            self.encoder.append(ResnetBottleneckBlock(width // 2, width, layer + 1, **geometry(layer + 1), **common))
            channels = width
        self.decoder = nn.ModuleList()
        for layer in reversed(range(num_layers - 1)):
            width //= 2
            self.decoder.append(UpsampleUnaryBlock(channels, skip_channels[layer], width, layer,
                                                   bn_momentum=bn_momentum))
            channels = width
        self.out_channels = channels
        self.head = nn.Sequential(UnaryBlock(channels, first_features, use_bn=False),
                                  nn.Linear(first_features, num_classes))

    def forward(self, features: torch.Tensor, pyramid: Pyramid) -> tuple[torch.Tensor, torch.Tensor]:
        if pyramid.num_layers < self.num_layers:
            raise SogmError(f"KPFCNN has {self.num_layers} layers but the pyramid only {pyramid.num_layers}")
        if features.shape[0] != pyramid.points[0].shape[0]:
            raise SogmError(f"{features.shape[0]} feature rows for {pyramid.points[0].shape[0]} layer-0 points")
        x = self.encoder[0](features, pyramid)
        skips = []
        for i in range(1, len(self.encoder), 2):
            skips.append(x)
            x = self.encoder[i + 1](self.encoder[i](x, pyramid), pyramid)
        for block in self.decoder:
            x = block(x, skips.pop(), pyramid)
        return x, self.head(x)
