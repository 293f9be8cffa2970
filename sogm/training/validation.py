"""Streaming validation metrics for training: dynamic-channel AP and soft-IoU at chosen horizons.

The evaluation of record is `sogm eval` (sogm.evaluation.metrics, scikit-learn AP). During training we need something
cheap that adds up over batches and processes, so this keeps per-horizon histograms of the predicted
probability of positive and negative pixels (100 bins, like the original evaluation's 100 thresholds) and
integrates precision over recall from them; it matches scikit-learn's AP up to the binning of the scores.
"""

from __future__ import annotations

import torch

from sogm.core.grid import GridConfig

POSITIVE = 0.01  # GT dynamic value above which a pixel is positive (FACTS.md section 5)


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
            import torch.distributed as dist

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
