"""SOGM metrics per channel and horizon step: AP, soft-IoU, best F1, MSE (docs/pipeline.md, "Evaluation").

- A pixel is positive when its target is > 0.01 (the original's threshold); only valid steps count.
- AP is scikit-learn's definition, sum_k (R_k - R_{k-1}) P_k over the distinct score thresholds, pooled over every
  pixel of every frame. Scores are accumulated in `n_bins` equal histogram bins (streaming, bounded memory), so
  the AP is exactly sklearn's AP of the scores quantised to those bins (tests check this against sklearn).
- best F1: the maximum of 2PR / (P + R) over the same thresholds; best_f1_threshold is the score at which it is
  reached (the lower edge of its bin: pixels at or above it are called positive). sogm.inference.calibration uses it.
- soft-IoU (Waymo occupancy-flow): sum(p y) / (sum(p) + sum(y) - sum(p y)) per frame with y the positive mask,
  averaged over the frames whose target has positives at that step (empty targets are skipped).
- MSE: mean of (p - target)^2 over the valid pixels (target values, not the positive mask).
Undefined values (no positives at a step) are NaN, written as null in JSON.
"""

from __future__ import annotations

import math
import warnings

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
        self.hist = np.zeros(t * c * 2 * n_bins, np.int64)  # [t, c, positive?, bin]
        self.sq_err = np.zeros((t, c))
        self.n_pixels = np.zeros(t)  # per step (the same for every channel)
        self.iou_sum = np.zeros((t, c))
        self.iou_frames = np.zeros((t, c))
        self.n_frames = 0

    def update(self, pred, target, valid) -> None:
        """Accumulate a batch (torch tensors or numpy arrays, any device; the sums run in numpy on the CPU)."""
        pred, target, valid = (_numpy(pred, np.float32), _numpy(target, np.float32), _numpy(valid, bool))
        b, t, c, h, w = target.shape
        if pred.shape != target.shape or valid.shape != (b, t) or t != self.n_steps or c != len(self.channels):
            raise ValueError(f"pred {pred.shape}, target {target.shape}, valid {valid.shape} "
                             f"do not fit {self.n_steps} steps x {len(self.channels)} channels")
        step = np.nonzero(valid)[1]  # (n,) the step of every valid (frame, step) plane
        p = np.clip(pred[valid], 0, 1)  # (n, C, H, W)
        y = target[valid]
        pos = y > self.threshold
        # one histogram over (step, channel, positive, bin): a flat int32 key per pixel, one bincount
        key = (p * self.n_bins).astype(np.int32)
        np.minimum(key, self.n_bins - 1, out=key)
        key += pos.astype(np.int32) * self.n_bins
        key += (((step[:, None] * c + np.arange(c)) * 2 * self.n_bins).astype(np.int32))[:, :, None, None]
        self.hist += np.bincount(key.ravel(), minlength=len(self.hist))
        np.add.at(self.sq_err, step, np.square(p - y).sum((2, 3), dtype=np.float64))
        np.add.at(self.n_pixels, step, float(h * w))
        inter = (p * pos).sum((2, 3), dtype=np.float64)
        n_pos = pos.sum((2, 3))
        union = p.sum((2, 3), dtype=np.float64) + n_pos - inter
        has = n_pos > 0  # frames with an empty target are skipped (Waymo)
        np.add.at(self.iou_sum, step, np.where(has, inter / np.maximum(union, 1e-12), 0.0))
        np.add.at(self.iou_frames, step, has.astype(np.float64))
        self.n_frames += b

    def add(self, other: "SOGMMetrics") -> "SOGMMetrics":
        """Add another accumulator's counts (same steps, channels and bins): the metrics of both sets of frames
        pooled, as if every batch had gone to this one."""
        if (other.n_steps, other.channels, other.n_bins, other.threshold) != \
                (self.n_steps, self.channels, self.n_bins, self.threshold):
            raise ValueError("cannot pool SOGMMetrics of other steps, channels, bins or threshold")
        for name in ("hist", "sq_err", "n_pixels", "iou_sum", "iou_frames"):
            getattr(self, name).__iadd__(getattr(other, name))
        self.n_frames += other.n_frames
        return self

    def _curves(self):
        """Per (step, channel), highest score first over the bins: tp, precision, recall, n_pos."""
        _, tp, precision = precision_curve(self.hist.reshape(self.n_steps, len(self.channels), 2, self.n_bins))
        n_pos = tp[..., -1]
        with np.errstate(invalid="ignore", divide="ignore"):
            recall = tp / n_pos[..., None]
        return tp, precision, recall, n_pos

    def best_fbeta(self, beta: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(T, C) best F-beta and the score at which it is reached (the lower edge of its bin: pixels at or above
        it are called positive); NaN where a step has no positives. beta > 1 weighs recall up."""
        _, precision, recall, n_pos = self._curves()
        b2 = beta * beta
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(precision + recall > 0, (1 + b2) * precision * recall / (b2 * precision + recall), 0.0)
        best = np.where(n_pos > 0, f.max(-1), np.nan)
        # bin i of the highest-first order starts at score (n_bins - 1 - i) / n_bins
        threshold = np.where(n_pos > 0, (self.n_bins - 1 - f.argmax(-1)) / self.n_bins, np.nan)
        return best, threshold

    def lowest_threshold_with_precision(self, min_precision: float) -> np.ndarray:
        """(T, C) the lowest score (a bin's lower edge) at which the pixels at or above it are still at least
        `min_precision` positive, NaN where a step has no positives. Where no score is, it is the lowest score
        above every pixel's (bins nobody reached count as precise), at most 1.0."""
        _, precision, _, n_pos = self._curves()
        ok = precision >= min_precision
        last = self.n_bins - 1 - np.argmax(ok[..., ::-1], -1)  # the last qualifying bin, highest-first order
        threshold = np.where(ok.any(-1), (self.n_bins - 1 - last) / self.n_bins, 1.0)
        return np.where(n_pos > 0, threshold, np.nan)

    def at_thresholds(self, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, C) precision and recall of calling the pixels at or above `thresholds` (T, C) positive, to the bin
        (a threshold inside a bin counts that whole bin); NaN where a threshold is NaN or a step has no positives."""
        _, precision, recall, n_pos = self._curves()
        th = np.asarray(thresholds, np.float64)
        if th.shape != n_pos.shape:
            raise ValueError(f"thresholds of shape {th.shape}, expected {n_pos.shape}")
        first_bin = np.clip(np.floor(np.nan_to_num(th) * self.n_bins + 1e-9).astype(int), 0, self.n_bins - 1)
        at = (self.n_bins - 1 - first_bin)[..., None]  # its place in the highest-first order
        bad = ~np.isfinite(th) | (n_pos == 0)
        pick = lambda curve: np.where(bad, np.nan, np.take_along_axis(curve, at, -1)[..., 0])  # noqa: E731
        return pick(precision), pick(recall)

    def compute(self) -> dict:
        """-> {channel: {metric: [value per step] (NaN where undefined), "n_positive": [...]}}."""
        t, c = self.n_steps, len(self.channels)
        hist = self.hist.reshape(t, c, 2, self.n_bins)
        ap, n_pos = average_precision(hist), hist[:, :, 1].sum(-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mse = self.sq_err / self.n_pixels[:, None]
            iou = self.iou_sum / self.iou_frames
        f1, f1_threshold = self.best_fbeta(1.0)
        out = {}
        for k, name in enumerate(self.channels):
            out[name] = {"ap": ap[:, k].tolist(), "soft_iou": iou[:, k].tolist(), "best_f1": f1[:, k].tolist(),
                         "best_f1_threshold": f1_threshold[:, k].tolist(), "mse": mse[:, k].tolist(),
                         "n_positive": n_pos[:, k].astype(int).tolist()}
        return out


def precision_curve(hist: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score histograms (..., 2 (negative, positive), n_bins) -> positives per bin, cumulative true positives and
    precision, each (..., n_bins), highest score first."""
    hist = np.asarray(hist, np.float64)
    neg, pos = hist[..., 0, ::-1], hist[..., 1, ::-1]
    tp, fp = np.cumsum(pos, -1), np.cumsum(neg, -1)
    return pos, tp, np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)


def average_precision(hist: np.ndarray) -> np.ndarray:
    """AP from score histograms (..., 2 (negative, positive), n_bins) -> (...); NaN without positives."""
    pos, tp, precision = precision_curve(hist)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (pos * precision).sum(-1) / tp[..., -1]


MIN_BLOCKS = 10  # fewer blocks give no bootstrap interval


class BlockHistograms:
    """One channel's score histograms per method and per block of frames, for paired block-bootstrap
    intervals of AP differences (`ap_difference_interval`).

    A block is a few consecutive seconds of one session: neighbouring frames share most of their 4 s future and
    their people, so resampling frames one by one would count one crowd event many times over and give intervals
    far too narrow (`sogm eval` takes blocks as long as the horizon).
    update(method, blocks, pred, target, valid) per batch, with the block key of each sample."""

    def __init__(self, n_steps: int, channel: int, n_bins: int = 1000, positive_threshold: float = POSITIVE_THRESHOLD):
        self.n_steps, self.channel, self.n_bins, self.threshold = n_steps, channel, n_bins, positive_threshold
        self.hists: dict[str, dict] = {}  # method -> {block: (T, 2, n_bins) int32}

    def update(self, method: str, blocks: list, pred, target, valid) -> None:
        pred = _numpy(pred, np.float32)[:, :, self.channel]
        target, valid = _numpy(target, np.float32)[:, :, self.channel], _numpy(valid, bool)
        per_block = self.hists.setdefault(method, {})
        t, n = self.n_steps, self.n_bins
        for b, block in enumerate(blocks):
            key = np.minimum((np.clip(pred[b], 0, 1) * n).astype(np.int32), n - 1)
            key += (target[b] > self.threshold).astype(np.int32) * n
            key += (np.arange(t, dtype=np.int32) * 2 * n)[:, None, None]
            counts = np.bincount(key[valid[b]].ravel(), minlength=t * 2 * n).reshape(t, 2, n).astype(np.int32)
            if block in per_block:
                per_block[block] += counts
            else:
                per_block[block] = counts

    def ap_difference_interval(self, method: str, baselines, blocks=None, level: float = 0.95,
                               n_resamples: int = 1000, seed: int = 0):
        """The AP of `method` minus the best of `baselines` at each step, over the chosen blocks (default all),
        as (point estimate, low, high), each (T,): the level's central interval of the same difference over
        `n_resamples` resamples of the blocks with replacement, the same resample for every method (paired).
        The interval is NaN with fewer than MIN_BLOCKS blocks (a handful of blocks resample to nearly the same
        set, so the interval would be far too narrow), and at steps where over 5 % of the resamples hold no
        positive (the rest would all hold the few blocks that do)."""
        names = [method, *baselines]
        missing = [m for m in names if m not in self.hists]
        if missing:
            raise ValueError(f"no block histograms of {missing}")
        chosen = list(self.hists[method]) if blocks is None else list(blocks)
        if not chosen:
            raise ValueError("no blocks to resample")
        stacks = {m: np.stack([self.hists[m][k] for k in chosen]).reshape(len(chosen), -1).astype(np.float64)
                  for m in names}
        shape = (self.n_steps, 2, self.n_bins)

        def difference(weights: np.ndarray) -> np.ndarray:  # (R, n_blocks) -> (R, T)
            ap = {m: average_precision((weights @ h).reshape(len(weights), *shape)) for m, h in stacks.items()}
            with np.errstate(invalid="ignore"):
                return ap[method] - np.max([ap[b] for b in baselines], axis=0)

        estimate = difference(np.ones((1, len(chosen))))[0]
        rng = np.random.default_rng(seed)
        samples = []
        for start in range(0, n_resamples, 100):  # 100 resamples at a time bound the memory
            r = min(100, n_resamples - start)
            weights = rng.multinomial(len(chosen), np.full(len(chosen), 1 / len(chosen)), size=r)
            samples.append(difference(weights.astype(np.float64)))
        samples = np.concatenate(samples)
        tail = 100 * (1 - level) / 2
        with warnings.catch_warnings():  # steps without positives in any resample stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            low, high = np.nanpercentile(samples, [tail, 100 - tail], axis=0)
        unsure = (np.isnan(samples).mean(0) > 0.05) | (len(chosen) < MIN_BLOCKS)
        low[unsure], high[unsure] = np.nan, np.nan
        return estimate, low, high


def _numpy(x, dtype) -> np.ndarray:
    if torch.is_tensor(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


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
