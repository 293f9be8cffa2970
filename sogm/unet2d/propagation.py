"""Recurrent propagation of the 2D state into the future: x_{t+1} = f_t(x_t), logits_t = head_t(x_t)."""

from __future__ import annotations

import torch
from torch import nn

from sogm.unet2d.unet import resnet_stack


class Propagation(nn.Module):
    """`steps` recurrent blocks of ResNet blocks, each with its own 1x1 conv to `n_channels` logits.

    With `shared=True` one block's convolutions are applied at every step (the heads stay per step), for small
    CPU models. `per_step_norm=True` (with shared) gives each step its own BatchNorm over the shared convs: the
    state's statistics change along the horizon, and one shared BatchNorm would average them into running
    statistics that fit no step, so eval-mode outputs drift from train-mode ones (seen on a trained `small` run).
    x0: (B, C, H, W) state at t = 0 -> logits (B, steps, n_channels, H, W) for t = 1 .. steps.
    """

    def __init__(self, channels: int, steps: int = 40, blocks: int = 2, n_channels: int = 3, shared: bool = False,
                 ratio: int = 4, bn_momentum: float = 0.02, per_step_norm: bool = False):
        super().__init__()
        self.steps = steps
        self.shared = shared and not per_step_norm  # one module reused; else one module per step
        make = lambda: resnet_stack(channels, channels, blocks, ratio=ratio, bn_momentum=bn_momentum)  # noqa: E731
        self.blocks = nn.ModuleList(make() for _ in range(1 if self.shared else steps))
        if shared and per_step_norm:
            tie_convs(self.blocks)
        self.heads = nn.ModuleList(nn.Conv2d(channels, n_channels, 1) for _ in range(steps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = []
        for t in range(self.steps):
            x = self.blocks[0 if self.shared else t](x)
            out.append(self.heads[t](x))
        return torch.stack(out, dim=1)


def tie_convs(blocks: nn.ModuleList) -> None:
    """Make every block use the conv weights of blocks[0] (same Parameter objects); other layers stay per block."""
    convs0 = [m for m in blocks[0].modules() if isinstance(m, nn.Conv2d)]
    for block in blocks[1:]:
        for m, m0 in zip([m for m in block.modules() if isinstance(m, nn.Conv2d)], convs0):
            m.weight = m0.weight
            if m0.bias is not None:
                m.bias = m0.bias
