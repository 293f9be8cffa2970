"""SOGM metrics per channel and horizon step: AP, soft-IoU, best F1, MSE (FACTS.md section 5).

- A pixel is positive when its target is > 0.01 (the original's threshold); only valid steps count.
- AP is scikit-learn's definition, sum_k (R_k - R_{k-1}) P_k over the distinct score thresholds, pooled over every
  pixel of every frame. Scores are accumulated in `n_bins` equal histogram bins (streaming, bounded memory), so
  the AP is exactly sklearn's AP of the scores quantised to those bins (tests check this against sklearn).
- best F1: the maximum of 2PR / (P + R) over the same thresholds.
- soft-IoU (Waymo occupancy-flow): sum(p y) / (sum(p) + sum(y) - sum(p y)) per frame with y the positive mask,
  averaged over the frames whose target has positives at that step (empty targets are skipped).
- MSE: mean of (p - target)^2 over the valid pixels (target values, not the positive mask).
Undefined values (no positives at a step) are NaN, written as null in JSON.
"""

from __future__ import annotations

import math

import numpy as np
import torch

POSITIVE_THRESHOLD = 0.01
METRICS = ("ap", "soft_iou", "best_f1", "mse")
SUMMARY_SECONDS = (1, 2, 3, 4)


class SOGMMetrics:
    """Streaming accumulator. update(pred, target, valid) per batch, then compute().

    pred, target: (B, T, C, H, W) (probabilities / target values in [0, 1]); valid: (B, T) bool.
    """

    def __init__(self, n_steps: int = 41, channels: tuple[str, ...] = ("permanent", "movable", "dynamic"),
                 n_bins: int = 1000, positive_threshold: float = POSITIVE_THRESHOLD):
        self.n_steps, self.channels, self.n_bins = n_steps, tuple(channels), n_bins
        self.threshold = positive_threshold
        t, c = n_steps, len(self.channels)
        self.hist = torch.zeros(t * c * 2 * n_bins, dtype=torch.float64)  # [t, c, positive?, bin]
        self.sq_err = torch.zeros(t, c, dtype=torch.float64)
        self.n_pixels = torch.zeros(t, dtype=torch.float64)  # per step (same for every channel)
        self.iou_sum = torch.zeros(t, c, dtype=torch.float64)
        self.iou_frames = torch.zeros(t, c, dtype=torch.float64)
        self.n_frames = 0

    @torch.no_grad()
    def update(self, pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> None:
        pred, target, valid = torch.as_tensor(pred), torch.as_tensor(target), torch.as_tensor(valid)
        pred = pred.to(target.device, torch.float32).clamp(0, 1)
        target = target.float()
        b, t, c, h, w = target.shape
        if pred.shape != target.shape or valid.shape != (b, t) or t != self.n_steps or c != len(self.channels):
            raise ValueError(f"pred {tuple(pred.shape)}, target {tuple(target.shape)}, valid {tuple(valid.shape)} "
                             f"do not fit {self.n_steps} steps x {len(self.channels)} channels")
        valid = valid.to(target.device, torch.bool)
        pos = target > self.threshold
        # histogram of (step, channel, positive, bin) over valid pixels
        bins = (pred * self.n_bins).long().clamp_(max=self.n_bins - 1)
        step_ch = (torch.arange(t, device=pred.device)[:, None] * c + torch.arange(c, device=pred.device))
        flat = (step_ch[None, :, :, None, None] * 2 + pos.long()) * self.n_bins + bins
        flat = flat[valid]  # (n_valid, C, H, W)
        self.hist += torch.bincount(flat.reshape(-1), minlength=self.hist.numel()).double().cpu()
        vmask = valid[:, :, None].double()
        self.sq_err += (((pred - target) ** 2).sum((-1, -2)).double() * vmask).sum(0).cpu()
        self.n_pixels += (valid.double() * h * w).sum(0).cpu()
        posf = pos.float()
        inter = (pred * posf).sum((-1, -2)).double()
        union = pred.sum((-1, -2)).double() + posf.sum((-1, -2)).double() - inter
        has = (posf.sum((-1, -2)) > 0) & valid[:, :, None]
        self.iou_sum += torch.where(has, inter / union.clamp(min=1e-12), torch.zeros_like(inter)).sum(0).cpu()
        self.iou_frames += has.double().sum(0).cpu()
        self.n_frames += b

    def compute(self) -> dict:
        """-> {channel: {metric: [value per step] (NaN where undefined), "n_positive": [...]}}."""
        t, c = self.n_steps, len(self.channels)
        hist = self.hist.view(t, c, 2, self.n_bins).numpy()
        neg, pos = hist[:, :, 0, ::-1], hist[:, :, 1, ::-1]  # highest score first
        tp, fp = np.cumsum(pos, -1), np.cumsum(neg, -1)
        n_pos = tp[..., -1]
        with np.errstate(invalid="ignore", divide="ignore"):
            precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
            recall = tp / n_pos[..., None]
            ap = (np.diff(np.concatenate([np.zeros((t, c, 1)), tp], -1), axis=-1) * precision).sum(-1) / n_pos
            f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0).max(-1)
            f1 = np.where(n_pos > 0, f1, np.nan)
            mse = (self.sq_err / self.n_pixels[:, None]).numpy()
            iou = (self.iou_sum / self.iou_frames).numpy()
        out = {}
        for k, name in enumerate(self.channels):
            out[name] = {"ap": ap[:, k].tolist(), "soft_iou": iou[:, k].tolist(), "best_f1": f1[:, k].tolist(),
                         "mse": mse[:, k].tolist(), "n_positive": n_pos[:, k].astype(int).tolist()}
        return out


def summarise(per_step: list[float], dt: float = 0.1) -> dict:
    """A metric over steps 0..T -> {"1s", "2s", "3s", "4s", "mean"} (mean over steps 1..T, i.e. 0.1 .. 4 s)."""
    v = np.asarray(per_step, dtype=np.float64)
    out = {}
    for s in SUMMARY_SECONDS:
        k = int(round(s / dt))
        out[f"{s}s"] = float(v[k]) if k < len(v) else float("nan")
    future = v[1:]
    out["mean"] = float(np.nanmean(future)) if np.isfinite(future).any() else float("nan")
    return out


def with_summaries(per_channel: dict, dt: float = 0.1) -> dict:
    """Add a "summary" entry {metric: summarise(...)} to each channel of SOGMMetrics.compute()."""
    return {ch: {**m, "summary": {k: summarise(m[k], dt) for k in METRICS}} for ch, m in per_channel.items()}


def to_json_safe(obj):
    """NaN / inf -> None, recursively (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: to_json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json_safe(v) for v in obj]
    return obj
