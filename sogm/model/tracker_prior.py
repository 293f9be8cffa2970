"""The tracker's forecast inside the network, and the learnt blend that starts from it (net2d.tracker_prior).

A run with grid.track_velocity reads the navigator's constant-velocity tracker as two input grids (vx, vy in
m/s per cell, zero where nothing tracked moves: sogm.labels.tracks). With the network's own t = 0 dynamic
prediction they make the tracker baseline's forecast: what is there now, carried on at its tracked velocity
(sogm.evaluation.baselines.TrackedVelocity moves the labelled points; here the network's own present moves,
which needs no labels). A network trained for minutes on a CPU forecasts worse than that beyond a second,
though it reads the same grids, so with tracker_prior it does not have to rediscover it: its dynamic output is
a learnt per-step blend, in logits, of its own forecast and the tracker's, that starts as the tracker's alone
(own weight 0, tracker weight 1). The blend is trained by a loss of its own on detached inputs (SOGMLoss), so
the network's own forecast keeps learning as before and the blend learns how far to trust each, step by step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sogm.model.propagation import PROB_EPS, splat

MOVING_SPEED = 0.05  # m/s: a cell whose tracked velocity is above this holds something the tracker sees move


def filled_velocity(velocity: torch.Tensor) -> torch.Tensor:
    """velocity (B, 2, H, W) with each still cell given the mean velocity of the moving cells around it (3 x 3):
    the network's present spreads a cell or so beyond the tracked points, and that edge should move with them."""
    v = velocity.float()
    moving = (torch.hypot(v[:, 0], v[:, 1]) > MOVING_SPEED).float()[:, None]
    around = F.avg_pool2d(v * moving, 3, 1, 1) / F.avg_pool2d(moving, 3, 1, 1).clamp(min=1e-6)  # 0 if none
    return torch.where(moving > 0, v, around)


def tracker_forecast(present: torch.Tensor, velocity: torch.Tensor, n_steps: int, dt: float,
                     dl: float) -> torch.Tensor:
    """present (B, 1, H, W) probabilities, velocity (B, 2, H, W) m/s (x = columns, y = rows) -> (B, n_steps, H, W):
    step k is the present moved k dt along its cells' velocity (mass-conserving bilinear splat), clipped at 1."""
    cells_per_step = filled_velocity(velocity) * (dt / dl)
    p = present.float()
    return torch.cat([splat(p, k * cells_per_step) for k in range(n_steps)], 1).clamp(max=1.0)


class TrackerBlend(nn.Module):
    """Per step k: logit_k = a_k own_k + b_k logit(tracker_k) + c_k, starting at a = 0, b = 1, c = 0 (the
    tracker's forecast of the network's own present). Inputs are detached: only these 3 numbers per step learn
    from the blend's loss."""

    def __init__(self, n_steps: int):
        super().__init__()
        self.own = nn.Parameter(torch.zeros(n_steps))
        self.tracker = nn.Parameter(torch.ones(n_steps))
        self.bias = nn.Parameter(torch.zeros(n_steps))

    def forward(self, own_logits: torch.Tensor, velocity: torch.Tensor, dt: float, dl: float) -> torch.Tensor:
        """own_logits (B, n_steps, H, W) (step 0: the present), velocity (B, 2, H, W) m/s -> (B, n_steps, H, W)."""
        own = own_logits.detach().float()
        prior = tracker_forecast(torch.sigmoid(own[:, :1]), velocity, own.shape[1], dt, dl)
        prior_logit = torch.logit(prior.clamp(PROB_EPS, 1 - PROB_EPS))
        view = lambda p: p.view(1, -1, 1, 1)  # noqa: E731
        return view(self.own) * own + view(self.tracker) * prior_logit + view(self.bias)
