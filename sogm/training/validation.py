"""Validation during training: mean loss terms, and streaming dynamic-channel AP and soft-IoU at chosen horizons.

The evaluation of record is `sogm eval` (sogm.evaluation.metrics, scikit-learn AP). During training we need something
cheap that adds up over batches and processes, so this keeps per-horizon histograms of the predicted
probability of positive and negative pixels (100 bins, like the original evaluation's 100 thresholds) and
integrates precision over recall from them; it matches scikit-learn's AP up to the binning of the scores.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from sogm.core.grid import GridConfig
from sogm.model.config import SOGMConfig
from sogm.training.data import to_device
from sogm.training.distributed import Dist, all_reduce_sum, unwrap
from sogm.training.step import LOSS_KEYS, forward_loss, loss_generator

POSITIVE = 0.01  # GT dynamic value above which a pixel is positive (docs/pipeline.md, "Evaluation")


class StreamingSOGMMetrics:
    """update(probs, target, valid) over batches, then compute(dist) -> {"dyn_ap_1s": ..., "dyn_siou_1s": ...}.

    probs, target: (B, T, 3, H, W); valid: (B, T) bool. Horizons are in seconds (multiples of grid.dt).
    """

    def __init__(self, grid: GridConfig, horizons: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0), bins: int = 100,
                 device: torch.device | str = "cpu"):
        self.steps = [round(h / grid.dt) for h in horizons if round(h / grid.dt) <= grid.n_future]
        self.names = [f"{grid.dt * s:g}s" for s in self.steps]
        self.bins = bins
        # allocated up front: under DDP a rank without validation batches still joins the all_reduce
        self.hist = torch.zeros(len(self.steps), 2, bins, dtype=torch.float64, device=device)  # negatives, positives
        self.iou = torch.zeros(len(self.steps), 3, dtype=torch.float64, device=device)  # sum(p*y), sum(p), sum(y)

    def update(self, probs: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> None:
        steps = torch.tensor(self.steps, device=probs.device)
        p = probs[:, steps, -1].float()  # (B, S, H, W) dynamic channel
        y = target[:, steps, -1].float().to(probs.device)
        v = valid[:, steps].to(probs.device)[..., None, None].expand_as(p)
        b = (p * self.bins).long().clamp_(0, self.bins - 1)
        pos = (y > POSITIVE).long()
        s = torch.arange(len(self.steps), device=probs.device)[None, :, None, None].expand_as(p)
        flat = (s * 2 + pos) * self.bins + b
        self.hist.view(-1).index_add_(0, flat[v], torch.ones_like(flat[v], dtype=torch.float64))
        pv, yv = p * v, y * v
        self.iou += torch.stack([(pv * yv).sum((0, 2, 3)), pv.sum((0, 2, 3)), yv.sum((0, 2, 3))], 1).double()

    def compute(self, d=None) -> dict[str, float]:
        hist, iou = self.hist, self.iou
        if d is not None and d.enabled:
            hist, iou = hist.clone(), iou.clone()
            dist.all_reduce(hist)
            dist.all_reduce(iou)
        out = {}
        for k, name in enumerate(self.names):
            neg, pos = hist[k, 0], hist[k, 1]
            tp = pos.flip(0).cumsum(0)  # predictions at or above each threshold, highest threshold first
            fp = neg.flip(0).cumsum(0)
            n_pos = pos.sum()
            if n_pos > 0:
                precision = tp / (tp + fp).clamp(min=1)
                recall = tp / n_pos
                d_recall = torch.diff(recall, prepend=recall.new_zeros(1))
                out[f"dyn_ap_{name}"] = float((precision * d_recall).sum())
                inter, sp, sy = iou[k]
                out[f"dyn_siou_{name}"] = float(inter / (sp + sy - inter).clamp(min=1e-9))
        return out


@torch.no_grad()
def validate(model, loss_fn, dataset, collate, config: SOGMConfig, d: Dist, device, amp, seed: int) -> dict:
    """Mean loss terms and dynamic-channel AP / soft-IoU at 1, 2, 3, 4 s over (at most val_batches) batches."""
    model = unwrap(model)  # no gradient sync needed, and ranks may run different numbers of batches
    model.eval()
    bs = config.train.batch_size
    n_batches = min(config.train.val_batches, math.ceil(len(dataset) / bs))
    # an even spread of frames over the validation sessions, split between ranks
    picks = np.linspace(0, len(dataset) - 1, min(len(dataset), n_batches * bs)).round().astype(int)
    mine = picks[d.rank::d.world_size].tolist()
    loader = DataLoader(dataset, batch_sampler=[mine[i:i + bs] for i in range(0, len(mine), bs)], collate_fn=collate)
    sums, count = None, 0
    metrics = StreamingSOGMMetrics(config.grid, device=device)
    for i, batch in enumerate(loader):
        batch = to_device(batch, device)
        terms = forward_loss(model, loss_fn, batch, amp, loss_generator(seed, -1 - i, d.rank, device))
        values = torch.stack([terms[k].detach().float() for k in LOSS_KEYS])
        sums = values if sums is None else sums + values
        count += 1
        metrics.update(torch.sigmoid(terms["logits"].float()), batch["sogm"], batch["future_valid"])
    model.train()
    keys = LOSS_KEYS
    if sums is None:
        sums = torch.zeros(len(keys), device=device)
    totals = all_reduce_sum(torch.cat([sums, torch.tensor([float(count)], device=device)]), d)
    result = {f"val/{k}": (totals[j] / totals[-1].clamp(min=1)).item() for j, k in enumerate(keys)}
    result.update({f"val/{k}": v for k, v in metrics.compute(d).items()})
    return result
