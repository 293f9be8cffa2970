"""The SOGM loss: 3D cross-entropy + BCE of the t = 0 and merged heads + masked, weighted propagation BCE."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from sogm.model.config import LossConfig
from sogm.model.propagation import advect, cell_coordinates, identity_grid


def merged_target(sogm: torch.Tensor, future_valid: torch.Tensor) -> torch.Tensor:
    """Static channels at t = 0 and the max over valid steps of the dynamic channel.

    sogm: (B, T, 3, H, W), future_valid: (B, T) bool -> (B, 3, H, W).
    """
    dyn = torch.where(future_valid[:, :, None, None], sogm[:, :, -1], torch.zeros_like(sogm[:, :, -1]))
    return torch.cat([sogm[:, 0, :-1], dyn.amax(dim=1, keepdim=False)[:, None]], dim=1)


def propagation_mask(logits: torch.Tensor, target: torch.Tensor, cfg: LossConfig,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """Pixels that enter the propagation BCE: GT positives, predicted positives, and random negatives.

    logits, target: (B, T, C, H, W) -> bool mask of the same shape. Random negatives are drawn per
    (sample, step, channel) plane with probability neg_ratio * positives / other pixels, so their expected
    count is neg_ratio times the GT positives. `generator` (on the logits' device) makes the draw reproducible.
    """
    pos = target > cfg.gt_positive
    predicted = torch.sigmoid(logits.detach().float()) > cfg.pred_positive
    rest = ~(pos | predicted)
    n_pos = pos.flatten(3).sum(-1).float()
    n_rest = rest.flatten(3).sum(-1).clamp(min=1).float()
    p = (cfg.neg_ratio * n_pos / n_rest).clamp(max=1.0)[..., None, None]
    draw = torch.rand(logits.shape, generator=generator, device=logits.device)
    return pos | predicted | (rest & (draw < p))


def flow_target(dynamic: torch.Tensor, future_valid: torch.Tensor, steps: int, window: int,
                refine: int = 0, refine_window: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the dynamic mass around each cell goes: a motion field read off the future target itself.

    dynamic (B, T, H, W) target, future_valid (B, T) -> flow (B, 2, H, W) in cells per step (x = column, then
    y = row, as Propagation's field) and mask (B, H, W) of the cells it holds for: dynamic at t = 0, step `steps`
    valid, and some dynamic mass within `window` cells at both times. The field is the shift of the mass's
    centroid in the (2 window + 1)^2 box around the cell between t = 0 and t = steps, divided by steps. That box
    must hold where a walker goes, so it also holds bystanders, whose mass drags the shift towards zero (against
    the simulator's tracks it read walkers ~20 % slow). `refine` mean-shift passes then re-read the shift with a
    person-sized (2 refine_window + 1)^2 box at t = 0 and the same box where the last estimate says the mass
    went, which leaves most bystanders out. It gives the flow a loss of its own, where the splatted BCE only has
    gradient for errors under one cell.
    """
    d0, dk = dynamic[:, 0].float(), dynamic[:, steps].float()
    xy = cell_coordinates(d0)

    def box_sums(d, half):  # (B, 3, H, W): the mass and its first moments in the box around every cell
        return F.avg_pool2d(torch.stack([d, d * xy[0], d * xy[1]], 1), 2 * half + 1, stride=1, padding=half,
                            count_include_pad=True)

    def centroid(sums):
        return sums[:, 1:] / sums[:, :1].clamp(min=1e-6)

    wide_k = box_sums(dk, window)
    flow = (centroid(wide_k) - centroid(box_sums(d0, window))) / steps
    mask = (d0 > 0) & (wide_k[:, 0] > 0) & future_valid[:, steps, None, None].to(d0.device)
    if refine > 0:
        near_0, near_k = box_sums(d0, refine_window), box_sums(dk, refine_window)
        c0, base = centroid(near_0), identity_grid(d0)
        for _ in range(refine):
            there = advect(near_k, base, -flow * steps)  # the box sums where the last estimate says the mass went
            flow = torch.where(there[:, :1] > 1e-3, (centroid(there) - c0) / steps, flow)
    return flow, mask


def step_weights(n_steps: int, cfg: LossConfig, device=None) -> torch.Tensor:
    """(n_steps,) linear from step_weight_first to step_weight_last."""
    return torch.linspace(cfg.step_weight_first, cfg.step_weight_last, n_steps, device=device)


class SOGMLoss(torch.nn.Module):
    """loss(out: SOGMOutput, labels3d (N0,), sogm (B, 41, 3, H, W), future_valid (B, 41)) -> dict of scalars.

    'total' is the weighted sum; the other entries are the unweighted terms (for logging).
    labels3d holds sogm.core.classes.Label values; 0 (uncertain) is ignored, 1..4 map to the 3D classes 0..3.
    """

    def __init__(self, cfg: LossConfig):
        super().__init__()
        self.cfg = cfg

    def forward(self, out, labels3d: torch.Tensor, sogm: torch.Tensor, future_valid: torch.Tensor,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        logits = (out.sogm if out.own is None else out.own).float()  # the network's own forecast
        sogm = sogm.to(logits.dtype)
        class_w = torch.tensor(cfg.class_weights, device=logits.device)[:, None, None]  # (3, 1, 1)
        pos_w = torch.tensor(cfg.pos_weights, device=logits.device)[:, None, None]

        target3d = labels3d.to(out.logits3d.device).long() - 1  # uncertain -> -1, ignored
        if (target3d >= 0).any():
            ce3d = F.cross_entropy(out.logits3d.float(), target3d, ignore_index=-1)
        else:
            ce3d = out.logits3d.sum() * 0.0

        bce_init = (F.binary_cross_entropy_with_logits(logits[:, 0], sogm[:, 0], reduction="none", pos_weight=pos_w)
                    * class_w).mean()
        merged = merged_target(sogm, future_valid)
        bce_merged = (F.binary_cross_entropy_with_logits(out.merged.float(), merged, reduction="none",
                                                         pos_weight=pos_w) * class_w).mean()

        prop_logits, prop_target = logits[:, 1:], sogm[:, 1:]
        valid = future_valid[:, 1:, None, None, None].to(logits.device)
        if cfg.prop_mask:
            mask = propagation_mask(prop_logits, prop_target, cfg, generator) & valid
            bce = F.binary_cross_entropy_with_logits(prop_logits, prop_target, reduction="none")
        else:
            mask = valid.expand_as(prop_logits)
            future_w = pos_w if cfg.prop_pos_weights is None else torch.tensor(
                cfg.prop_pos_weights, device=logits.device)[:, None, None]
            bce = F.binary_cross_entropy_with_logits(prop_logits, prop_target, reduction="none", pos_weight=future_w)
        w = (step_weights(prop_logits.shape[1], cfg, logits.device)[:, None, None, None] * class_w) * mask
        bce_prop = (bce * w).sum() / mask.sum().clamp(min=1)

        total = cfg.w_3d * ce3d + cfg.w_init * bce_init + cfg.w_merged * bce_merged + cfg.w_prop * bce_prop
        terms = {"ce3d": ce3d.detach(), "bce_init": bce_init.detach(), "bce_merged": bce_merged.detach(),
                 "bce_prop": bce_prop.detach()}
        flow = logits.new_zeros(())  # always a term: training logs and all-reduces a fixed set
        if cfg.w_flow > 0 and out.flow is not None:
            target, mask = flow_target(sogm[:, :, -1], future_valid, cfg.flow_steps, cfg.flow_window,
                                       cfg.flow_refine, cfg.flow_refine_window)
            err = F.smooth_l1_loss(out.flow.float(), target, reduction="none", beta=0.5).sum(1)
            flow = (err * mask).sum() / mask.sum().clamp(min=1)
            total = total + cfg.w_flow * flow
        blend = logits.new_zeros(())
        if out.own is not None:  # net2d.tracker_prior: the blend's own BCE, every step (its inputs are detached)
            dyn_valid = future_valid[:, :, None, None].to(logits.device)
            bce = F.binary_cross_entropy_with_logits(out.sogm[:, :, -1].float(), sogm[:, :, -1], reduction="none",
                                                     pos_weight=pos_w[-1])
            weights = torch.cat([torch.ones(1, device=logits.device),
                                 step_weights(bce.shape[1] - 1, cfg, logits.device)])
            blend = (bce * weights[:, None, None] * dyn_valid).sum() / dyn_valid.expand_as(bce).sum().clamp(min=1)
            total = total + cfg.w_blend * blend
        return {"total": total, **terms, "flow": flow.detach(), "blend": blend.detach()}
