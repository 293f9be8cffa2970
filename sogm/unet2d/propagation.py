"""Recurrent propagation of the 2D state into the future: x_{t+1} = f_t(x_t), logits_t = head_t(x_t)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sogm.unet2d.unet import resnet_stack

MAX_FLOW = 3.0  # cells per step an advected state may move (3 x 0.12 m / 0.1 s = 3.6 m/s)


class Propagation(nn.Module):
    """`steps` recurrent blocks of ResNet blocks, each with its own 1x1 conv to `n_channels` logits.

    With `shared=True` one block's convolutions are applied at every step (the heads stay per step), for small
    CPU models. `per_step_norm=True` (with shared and BatchNorm) gives each step its own BatchNorm over the shared
    convs: the state's statistics change along the horizon, and one shared BatchNorm would average them into
    running statistics that fit no step, so eval-mode outputs drift from train-mode ones.

    `advect=True` moves the state along a flow it carries before each step's blocks: channels 0, 1 are a motion
    field (x, y; MAX_FLOW * tanh, in cells per step) and the whole state, the field included, is resampled at
    p - flow(p) (semi-Lagrangian constant-velocity transport). A 3 x 3 conv alone can move content at most one
    cell per block and step, slower than a brisk walk on the 0.12 m / 0.1 s grid, and has to learn transport
    from scratch; the flow makes extrapolating a person's motion one quantity to predict at t = 0.
    x0: (B, C, H, W) state at t = 0 -> logits (B, steps, n_channels, H, W) for t = 1 .. steps.
    """

    def __init__(self, channels: int, steps: int = 40, blocks: int = 2, n_channels: int = 3, shared: bool = False,
                 ratio: int = 4, bn_momentum: float = 0.02, per_step_norm: bool = False, norm: str = "batch",
                 advect: bool = False):
        super().__init__()
        if advect and channels < 3:
            raise ValueError("an advected state needs at least 3 channels (2 of them are the flow)")
        self.steps, self.advect = steps, advect
        per_step_norm = per_step_norm and norm == "batch"  # only BatchNorm keeps statistics worth separating
        self.shared = shared and not per_step_norm  # one module reused; else one module per step
        make = lambda: resnet_stack(channels, channels, blocks, ratio=ratio, bn_momentum=bn_momentum,  # noqa: E731
                                    norm=norm)
        self.blocks = nn.ModuleList(make() for _ in range(1 if self.shared else steps))
        if shared and per_step_norm:
            tie_convs(self.blocks)
        self.heads = nn.ModuleList(nn.Conv2d(channels, n_channels, 1) for _ in range(steps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = []
        base = identity_grid(x) if self.advect else None
        for t in range(self.steps):
            if self.advect:
                x = advect(x, base)
            x = self.blocks[0 if self.shared else t](x)
            out.append(self.heads[t](x))
        return torch.stack(out, dim=1)


def identity_grid(x: torch.Tensor) -> torch.Tensor:
    """(1, H, W, 2) grid_sample coordinates (align_corners=True) of every cell of x (B, C, H, W) itself."""
    h, w = x.shape[-2:]
    ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1)[None]


def advect(x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
    """x (B, C, H, W) resampled at p - flow(p), flow = MAX_FLOW * tanh(x[:, :2]) cells (x then y)."""
    h, w = x.shape[-2:]
    flow = MAX_FLOW * torch.tanh(x[:, :2])
    scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], device=x.device, dtype=x.dtype)
    where = base - flow.permute(0, 2, 3, 1) * scale
    return F.grid_sample(x, where, mode="bilinear", padding_mode="zeros", align_corners=True)


def tie_convs(blocks: nn.ModuleList) -> None:
    """Make every block use the conv weights of blocks[0] (same Parameter objects); other layers stay per block."""
    convs0 = [m for m in blocks[0].modules() if isinstance(m, nn.Conv2d)]
    for block in blocks[1:]:
        for m, m0 in zip([m for m in block.modules() if isinstance(m, nn.Conv2d)], convs0):
            m.weight = m0.weight
            if m0.bias is not None:
                m.bias = m0.bias
