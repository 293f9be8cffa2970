"""Recurrent propagation of the 2D state into the future: x_{t+1} = f_t(x_t), logits_t = head_t(x_t)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from sogm.model.unet import resnet_stack

MAX_FLOW = 3.0  # cells per step an advected state may move (3 x 0.12 m / 0.1 s = 3.6 m/s)
MOVE_BIAS = -2.0  # an untrained share of probability that moves: sigmoid(-2) ~ 12 %
SPREAD_BIAS = -3.0  # an untrained spread rate: sigmoid(-3) ~ 5 % of the 3 x 3 mean mixed in per step
KEEP_BIAS = 3.0  # with keep_present, an untrained share of the present kept per step: sigmoid(3) ~ 95 %
# with keep_by_speed, the untrained fade per step and cell per step of speed: at 2 s a walker at 0.5 cells per
# step (0.6 m/s) keeps exp(-0.1 x 0.5 x 20) ~ 37 % as much of its present as someone standing (trained: ~0.07)
SPEED_FADE_INIT = 0.1
PROB_EPS = 1e-5  # probabilities are clamped to [eps, 1 - eps] to be returned as logits


class Propagation(nn.Module):
    """`steps` recurrent blocks of ResNet blocks, each with its own 1x1 conv to `n_channels` logits.

    With `shared=True` one block's convolutions are applied at every step (the heads stay per step), for small
    CPU models. `per_step_norm=True` (with shared and BatchNorm) gives each step its own BatchNorm over the shared
    convs: the state's statistics change along the horizon, and one shared BatchNorm would average them into
    running statistics that fit no step, so eval-mode outputs drift from train-mode ones.

    `advect=True` moves the prediction instead of re-predicting it. x0 then has 3 more channels in front, a
    motion field (x, y; MAX_FLOW * tanh of them, in cells per step) predicted at t = 0 without an activation (so
    both directions are alike) and the share of each cell's probability that moves (the rest stays and only
    spreads), and the initial logits enter too. At each step the moving probability, the field and the state
    move along the field (the probability by mass-conserving splatting, field and state by semi-Lagrangian
    resampling at p - flow(p)), the step's block updates the state, and the step's head (zero at the start)
    reads it into a change of the field (people turn) and a spread rate: the probability is mixed with its
    3 x 3 mean by that rate (uncertainty grows with the horizon). Probability is only moved and spread, never
    created, so a future cell can be likely only if something likely at t = 0 gets there: what is learnt is
    motion and its uncertainty, which carry over to unseen places, where free-form per-step logits learnt
    where people tend to be in the training worlds and scattered false positives over new ones. The static
    channels repeat t = 0 (the grid is fixed to the sensor at t = 0). An untrained propagation is thus the
    static-world baseline of its own t = 0 prediction, slightly blurred. `state_stride` > 1 (advect only)
    updates the state on a grid that many times coarser, whose changes are upsampled bilinearly; the
    probability and its field stay at full resolution. (A 3 x 3 conv alone moves content at most one cell per
    block and step, slower than a brisk walk on the grid.)
    `keep_present=True` (advect only) changes how the two parts combine: the present is kept whole and sharp,
    times a learnt keep rate per cell and step (the step's head has a 4th channel), and the moving share only
    adds probability where it lands (noisy-or), instead of being taken from the present. Mass conservation made
    every departure from the present cost the present: with a motion field read from 0.2 s of lidar, the loss
    traded sharp present cells for diluted, misplaced ones, and the forecast ranked people below its own
    present repeated.
    `keep_by_speed=True` (keep_present only) fades the kept present with the speed the field reads at t = 0,
    kept_t *= exp(-lambda t |v0|), with one learnt lambda > 0 and v0 detached (the fade must not bend the field).
    The per-step keep rate reads the advected state, which at a walker's old cells has come from behind them,
    and barely told walkers from standing people (runQ kept 48 % of walkers' present at 2 s and 62 % of
    standing people's; the truth keeps 1 % and 31 %), while the field itself tells them apart (0.66 against
    0.06 cells per step). A present that moves at v cells per step is gone from its cells after about its
    width / v steps, whatever the world, so the fade is tied to the field instead of learnt per place.
    forward(x0 (B, C (+3), H, W), init_logits (B, n_channels, H, W), needed with advect) -> logits
    (B, steps, n_channels, H, W) for t = 1 .. steps; the last channel is the dynamic one.
    """

    def __init__(self, channels: int, steps: int = 40, blocks: int = 2, n_channels: int = 3, shared: bool = False,
                 ratio: int = 4, bn_momentum: float = 0.02, per_step_norm: bool = False, norm: str = "batch",
                 advect: bool = False, state_stride: int = 1, keep_present: bool = False,
                 keep_by_speed: bool = False):
        super().__init__()
        if state_stride < 1 or (state_stride > 1 and not advect):
            raise ValueError(f"state_stride {state_stride}: must be >= 1, and > 1 only with advect")
        if keep_present and not advect:
            raise ValueError("keep_present combines the parts of an advecting propagation: needs advect")
        if keep_by_speed and not keep_present:
            raise ValueError("keep_by_speed fades the kept present: needs keep_present")
        self.steps, self.advect, self.state_stride, self.keep_present = steps, advect, state_stride, keep_present
        # lambda = softplus(raw), so it stays > 0
        self.speed_fade = (nn.Parameter(torch.tensor(math.log(math.expm1(SPEED_FADE_INIT)))) if keep_by_speed
                           else None)
        per_step_norm = per_step_norm and norm == "batch"  # only BatchNorm keeps statistics worth separating
        self.shared = shared and not per_step_norm  # one module reused; else one module per step
        make = lambda: resnet_stack(channels, channels, blocks, ratio=ratio, bn_momentum=bn_momentum,  # noqa: E731
                                    norm=norm)
        self.blocks = nn.ModuleList(make() for _ in range(1 if self.shared else steps))
        if shared and per_step_norm:
            tie_convs(self.blocks)
        # per step: logits; with advect a change of the field (2), a spread rate (1) and with keep_present a keep
        # rate (1), zero at the start
        head_out = (4 if keep_present else 3) if advect else n_channels
        self.heads = nn.ModuleList(nn.Conv2d(channels, head_out, 1) for _ in range(steps))
        if advect:
            for head in self.heads:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)

    def forward(self, x: torch.Tensor, init_logits: torch.Tensor | None = None) -> torch.Tensor:
        if self.advect:
            return self._transport(x, init_logits)
        out = []
        for t in range(self.steps):
            x = self.blocks[0 if self.shared else t](x)
            out.append(self.heads[t](x))
        return torch.stack(out, dim=1)

    def _transport(self, x: torch.Tensor, init_logits: torch.Tensor | None) -> torch.Tensor:
        if init_logits is None:
            raise ValueError("an advecting propagation moves the initial prediction: pass init_logits")
        base, cells = identity_grid(x), cell_coordinates(x)
        flow, share, x = x[:, :2], torch.sigmoid(x[:, 2:3].float() + MOVE_BIAS), x[:, 3:]
        static = init_logits[:, :-1]
        # detached: the t = 0 head answers for the present alone. Else the future's loss, which can only raise a
        # future cell by raising what moves there, inflates the whole present map (median p 0.09 at t = 0)
        prob = torch.sigmoid(init_logits[:, -1:].detach().float())
        # part of each cell's probability stays (and spreads), the rest moves: a learnt field that is wrong
        # somewhere can only cost the share that trusted it, so the present is the default. With keep_present
        # only the moving share is mass; the present stays whole beside it.
        mass = share * prob if self.keep_present else torch.cat([share * prob, (1 - share) * prob], 1)
        stride, size = self.state_stride, x.shape[-2:]
        if stride > 1:  # the state steers smooth quantities (turns, spread), so it may live on a coarser grid
            x = F.avg_pool2d(x, stride, ceil_mode=True)
            coarse_base = identity_grid(x)
        present = prob  # with keep_by_speed it fades by exp(-lambda |v0|) per step, from the speed at t = 0
        if self.speed_fade is not None:
            speed = torch.hypot(*flow_cells(flow.detach()).split(1, dim=1))  # (B, 1, H, W); norm() is ~40x slower
            fade = torch.exp(-F.softplus(self.speed_fade) * speed)
        dynamic = []
        for t in range(self.steps):
            cells_per_step = flow_cells(flow)
            # before the field moves: each cell's mass goes where its own field says
            landed = splat(mass[:, :1], cells_per_step, cells)
            mass = landed if mass.shape[1] == 1 else torch.cat([landed, mass[:, 1:]], 1)
            # the field and state travel with content, but no gradient runs through where they are read from:
            # through the sampling positions each step's Jacobian holds the field's spatial derivative, sharp at a
            # person's edge, and their product over 40 steps reached gradient norms of 1e7 (runB1, from step ~600)
            # that the clip turned into steps which trained nothing else. The mass's splat keeps its gradient.
            carry = cells_per_step.detach()
            if stride == 1:
                moved = advect(torch.cat([flow, x], 1), base, carry)
                flow, x = moved[:, :2], moved[:, 2:]
            else:
                flow = advect(flow, base, carry)
                x = advect(x, coarse_base, F.avg_pool2d(carry, stride, ceil_mode=True) / stride)
            x = self.blocks[0 if self.shared else t](x)
            change = self.heads[t](x)
            if stride > 1:
                change = F.interpolate(change, size=size, mode="bilinear", align_corners=True)
            flow = flow + change[:, :2]
            mass = spread(mass, torch.sigmoid(change[:, 2:3].float() + SPREAD_BIAS))
            if self.keep_present:
                if self.speed_fade is not None:
                    present = present * fade
                kept = present * torch.sigmoid(change[:, 3:4].float() + KEEP_BIAS)
                moving = mass.clamp(max=1)
                dynamic.append(torch.addcmul(moving, kept, 1 - moving))  # noisy-or: 1 - (1 - kept)(1 - moving)
            else:
                dynamic.append(mass.sum(1, keepdim=True))
        dynamic = torch.logit(torch.stack(dynamic, 1).clamp(PROB_EPS, 1 - PROB_EPS)).to(static.dtype)
        return torch.cat([static[:, None].expand(-1, self.steps, -1, -1, -1), dynamic], 2)


def identity_grid(x: torch.Tensor) -> torch.Tensor:
    """(1, H, W, 2) float32 grid_sample coordinates (align_corners=True) of every cell of x (B, C, H, W) itself."""
    h, w = x.shape[-2:]
    ys = torch.linspace(-1, 1, h, device=x.device)
    xs = torch.linspace(-1, 1, w, device=x.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1)[None]


def cell_coordinates(x: torch.Tensor) -> torch.Tensor:
    """(2, H, W) float32 column and row index of every cell of x (B, C, H, W)."""
    h, w = x.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h, device=x.device, dtype=torch.float32),
                            torch.arange(w, device=x.device, dtype=torch.float32), indexing="ij")
    return torch.stack([xs, ys])


def flow_cells(flow_raw: torch.Tensor) -> torch.Tensor:
    """The motion field in cells per step (x, y) from its raw channels: MAX_FLOW * tanh, in float32."""
    with torch.autocast(flow_raw.device.type, enabled=False):
        return MAX_FLOW * torch.tanh(flow_raw.float())


def advect(x: torch.Tensor, base: torch.Tensor, flow: torch.Tensor | None = None) -> torch.Tensor:
    """x (B, C, H, W) resampled at p - flow(p), flow = MAX_FLOW * tanh(x[:, :2]) cells (x then y); pass `flow`
    when it is already at hand (flow_cells of the same channels).

    In float32 whatever the autocast: bf16 coordinates near +-1 are ~0.2 cells apart, an error the 40 steps add up."""
    h, w = x.shape[-2:]
    with torch.autocast(x.device.type, enabled=False):
        x32 = x.float()
        flow = flow_cells(x32[:, :2]) if flow is None else flow
        scale = torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)], device=x.device)
        where = base.float() - flow.permute(0, 2, 3, 1) * scale
        out = F.grid_sample(x32, where, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.to(x.dtype)


def spread(prob: torch.Tensor, rate: torch.Tensor) -> torch.Tensor:
    """Mix each cell's probability with its 3 x 3 mean by `rate` (mass-conserving away from the border)."""
    return torch.lerp(prob, box_mean3(prob), rate)  # (1 - rate) prob + rate mean


def box_mean3(x: torch.Tensor) -> torch.Tensor:
    """The mean of each cell's 3 x 3 neighbourhood of x (..., H, W), zeros outside: avg_pool2d(x, 3, 1, 1) as
    two separable sums of shifted slices, which run 1.5-2x faster than the pooling kernel on these small grids."""
    p = F.pad(x, (1, 1, 1, 1))
    rows = p[..., :, :-2] + p[..., :, 1:-1] + p[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


def splat(prob: torch.Tensor, flow: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
    """Forward transport that conserves mass: each cell's probability (B, 1, H, W) moves by its flow (B, 2, H, W,
    cells per step, x then y: flow_cells) and is shared bilinearly among the 4 cells around where it lands; mass
    that leaves the grid is gone. `cells`: cell_coordinates(prob), when at hand.
    Resampling (advect) would copy a cell's mass into every cell whose backward flow points at it, and a loss
    that rewards probability near people learns to exploit that to create mass everywhere. Overlapping arrivals
    add up (clamped at 1 by the caller's logit)."""
    b, _, h, w = prob.shape
    with torch.autocast(prob.device.type, enabled=False):
        land = (cell_coordinates(prob) if cells is None else cells) + flow.float()  # (B, 2, H, W)
        # into a frame of cells around the grid (1 before, 2 after), cut off at the end: what lands outside is
        # clamped into the frame rather than masked (fewer small ops: this runs 40 times per prediction)
        lo = torch.full((1, 2, 1, 1), -1.0, device=land.device)
        hi = torch.tensor([w, h], dtype=land.dtype, device=land.device).view(1, 2, 1, 1)
        land = torch.clamp(land, min=lo, max=hi)
        corner = torch.floor(land)
        frac = land - corner
        fw = w + 3
        first = ((corner[:, 1] + 1) * fw + corner[:, 0] + 1).long()  # (B, H, W) the corner up and left
        idx = first[:, None] + torch.tensor([0, 1, fw, fw + 1], device=land.device).view(1, 4, 1, 1)
        wx = torch.stack([1 - frac[:, 0], frac[:, 0]], 1)
        wy = torch.stack([1 - frac[:, 1], frac[:, 1]], 1)
        wgt = (wy[:, :, None] * wx[:, None]).flatten(1, 2) * prob.float()  # (B, 4, H, W), corners (dy, dx)
        out = torch.zeros(b, (h + 3) * fw, device=prob.device).scatter_add_(1, idx.flatten(1), wgt.flatten(1))
        return out.view(b, 1, h + 3, fw)[:, :, 1:h + 1, 1:w + 1]


def tie_convs(blocks: nn.ModuleList) -> None:
    """Make every block use the conv weights of blocks[0] (same Parameter objects); other layers stay per block."""
    convs0 = [m for m in blocks[0].modules() if isinstance(m, nn.Conv2d)]
    for block in blocks[1:]:
        for m, m0 in zip([m for m in block.modules() if isinstance(m, nn.Conv2d)], convs0):
            m.weight = m0.weight
            if m0.bias is not None:
                m.bias = m0.bias
