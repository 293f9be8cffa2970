"""Which frames a training epoch draws: weighted sampling with replacement, split between processes, resumable."""

from __future__ import annotations

import torch
from torch.utils.data import Sampler

from sogm.core.errors import SogmError
from sogm.labels.samples import dynamic_weighted_sampler


class WeightedEpochSampler(Sampler):
    """Weighted sampling with replacement that is DistributedSampler-compatible and resumable.

    Each epoch draws one global sequence of `num_samples * world_size` indices from `weights`, seeded by
    (seed, epoch) only; rank r takes every world_size-th index starting at r, so ranks never share a draw.
    `set_epoch(epoch, start)` skips the first `start` indices of this rank's share (resuming mid-epoch).
    """

    def __init__(self, weights, num_samples: int, seed: int = 0, rank: int = 0, world_size: int = 1):
        self.weights = torch.as_tensor(weights, dtype=torch.float64)
        if len(self.weights) == 0 or not (self.weights >= 0).all() or self.weights.sum() <= 0:
            raise SogmError("sampler weights must be non-negative with a positive sum (is the dataset empty?)")
        self.num_samples, self.seed, self.rank, self.world_size = num_samples, seed, rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def indices(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        drawn = torch.multinomial(self.weights, self.num_samples * self.world_size, replacement=True, generator=g)
        return drawn[self.rank::self.world_size].tolist()

    def __iter__(self):
        return iter(self.indices()[self.start:])

    def __len__(self) -> int:
        return self.num_samples - self.start


def sample_weights(dataset, dynamic_weight: float) -> torch.Tensor:
    """Per-item weights over-weighting frames with dynamic points (the dataset module's sampler decides which)."""
    sampler = dynamic_weighted_sampler(dataset, weight=dynamic_weight)
    return torch.as_tensor(getattr(sampler, "weights", sampler), dtype=torch.float64)
