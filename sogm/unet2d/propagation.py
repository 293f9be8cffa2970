"""Recurrent propagation of the 2D state into the future: x_{t+1} = f_t(x_t), logits_t = head_t(x_t)."""

from __future__ import annotations

import torch
from torch import nn

from sogm.unet2d.unet import resnet_stack


class Propagation(nn.Module):
    """`steps` recurrent blocks of ResNet blocks, each with its own 1x1 conv to `n_channels` logits.

    With `shared=True` one block is applied at every step (the heads stay per step), for small CPU models.
    x0: (B, C, H, W) state at t = 0 -> logits (B, steps, n_channels, H, W) for t = 1 .. steps.
    """

    def __init__(self, channels: int, steps: int = 40, blocks: int = 2, n_channels: int = 3, shared: bool = False,
                 ratio: int = 4, bn_momentum: float = 0.02):
        super().__init__()
        self.steps = steps
        self.shared = shared
        n_blocks = 1 if shared else steps
        self.blocks = nn.ModuleList(resnet_stack(channels, channels, blocks, ratio=ratio, bn_momentum=bn_momentum)
                                    for _ in range(n_blocks))
        self.heads = nn.ModuleList(nn.Conv2d(channels, n_channels, 1) for _ in range(steps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = []
        for t in range(self.steps):
            x = self.blocks[0 if self.shared else t](x)
            out.append(self.heads[t](x))
        return torch.stack(out, dim=1)
