"""The multi-scale input of KP-FCNN: per layer points, neighbours, pooling and upsampling indices."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import torch

from sogm.core.errors import SogmError
from sogm.model.kpconv.neighbors import cpu_single_thread, radius_neighbors, run_parallel
from sogm.model.kpconv.subsampling import grid_subsample

# Layer-0 points from which the searches run on threads: 2 threads took 1.08x the time of one for 3.6k points
# (the `small` preset's input) and 0.65x for 38.5k (benchmarks/RESULTS.md)
_PARALLEL_MIN_POINTS = 10_000


@dataclass
class Pyramid:
    """Per layer l = 0..L-1 (layer 0 = the input points, layer l subsampled at first_dl * 2**l):

    points[l] (N_l, 3) float, lengths[l] (B,) long,
    neighbors[l] (N_l, H_l): conv neighbours of layer-l points among layer-l points (radius conv_radius * dl_l),
    pools[l] (N_{l+1}, H_l), l < L-1: layer-l neighbours of layer-(l+1) points (same radius), for strided blocks,
    upsamples[l] (N_l, 1), l < L-1: nearest layer-(l+1) point of each layer-l point (radius 2 * conv radius).
    All index matrices are sorted by distance and padded with the shadow index (the support count).
    """

    points: list[torch.Tensor] = field(default_factory=list)
    lengths: list[torch.Tensor] = field(default_factory=list)
    neighbors: list[torch.Tensor] = field(default_factory=list)
    pools: list[torch.Tensor] = field(default_factory=list)
    upsamples: list[torch.Tensor] = field(default_factory=list)

    @property
    def num_layers(self) -> int:
        return len(self.points)

    def to(self, device, non_blocking: bool = False) -> "Pyramid":
        move = lambda ts: [t.to(device, non_blocking=non_blocking) for t in ts]  # noqa: E731
        return Pyramid(move(self.points), move(self.lengths), move(self.neighbors), move(self.pools),
                       move(self.upsamples))

    def pin_memory(self) -> "Pyramid":
        """So a DataLoader with pin_memory=True can pin a batch holding a pyramid."""
        pin = lambda ts: [t.pin_memory() for t in ts]  # noqa: E731
        return Pyramid(pin(self.points), pin(self.lengths), pin(self.neighbors), pin(self.pools),
                       pin(self.upsamples))


def _check_input(points: torch.Tensor, lengths: torch.Tensor, num_layers: int, neighbor_limits) -> None:
    if points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise SogmError(f"pyramid points must be a float (N, 3) tensor, got {points.dtype} {tuple(points.shape)}")
    if lengths.dim() != 1 or int(lengths.sum()) != points.shape[0]:
        raise SogmError(f"pyramid lengths {lengths.tolist()[:8]} do not sum to the {points.shape[0]} points")
    if num_layers < 1:
        raise SogmError(f"a pyramid needs at least one layer, got num_layers={num_layers}")
    if neighbor_limits is not None and len(neighbor_limits) < num_layers:
        raise SogmError(f"{len(neighbor_limits)} neighbour limits given for {num_layers} layers")


@torch.no_grad()
def build_pyramid(
    points: torch.Tensor,
    lengths: torch.Tensor,
    num_layers: int = 5,
    first_dl: float = 0.12,
    conv_radius: float = 2.5,
    neighbor_limits: list[int] | None = None,
) -> Pyramid:
    """Build the pyramid on the device of `points` (CPU in a DataLoader collate, or GPU).

    points (N, 3) float32: layer 0, normally already grid-subsampled at first_dl. lengths (B,) long.
    neighbor_limits[l] caps the conv and pool neighbours of layer l (see neighbor_limits_from_data);
    None keeps every neighbour (exact, but the widest row sets the width of the whole matrix).
    """
    _check_input(points, lengths, num_layers, neighbor_limits)
    # Everything runs on one torch thread, the searches side by side on Python threads (see _build): after a
    # two-thread op torch's idle OpenMP thread spins on a core for a while, and would slow the searches' threads.
    threads = torch.get_num_threads() if points.device.type == "cpu" and len(points) >= _PARALLEL_MIN_POINTS else 1
    with cpu_single_thread(points.device):
        return _build(points, lengths.to(points.device, torch.long), num_layers, first_dl, conv_radius,
                      neighbor_limits, threads)


def _build(points, lengths, num_layers, first_dl, conv_radius, neighbor_limits, threads: int) -> Pyramid:
    pyr = Pyramid()
    dl = first_dl
    for layer in range(num_layers):  # the subsampled layers first: every search needs only them
        pyr.points.append(points)
        pyr.lengths.append(lengths)
        if layer < num_layers - 1:
            dl *= 2.0
            points, lengths, _, _ = grid_subsample(points, lengths, dl)
    searches, slots = [], []  # radius_neighbors arguments, and where each result goes
    dl = first_dl
    for layer in range(num_layers):
        radius = conv_radius * dl
        limit = None if neighbor_limits is None else int(neighbor_limits[layer])
        fine, fine_lengths = pyr.points[layer], pyr.lengths[layer]
        searches.append((fine, fine, fine_lengths, fine_lengths, radius, limit))
        slots.append(pyr.neighbors)
        if layer < num_layers - 1:
            coarse, coarse_lengths = pyr.points[layer + 1], pyr.lengths[layer + 1]
            searches.append((coarse, fine, coarse_lengths, fine_lengths, radius, limit))
            slots.append(pyr.pools)
            searches.append((fine, coarse, fine_lengths, coarse_lengths, 2.0 * radius, 1))
            slots.append(pyr.upsamples)
        dl *= 2.0
    # The searches are independent: on the CPU they run side by side on Python threads, one torch thread each
    # (torch releases the GIL inside ops), where one search at a time leaves the second core waiting on the
    # many short ops of a small cloud. In DataLoader workers torch has one thread, and this runs them in turn.
    # Below _PARALLEL_MIN_POINTS the threads cost more than they save (they contend for the GIL between ops).
    results = run_parallel(radius_neighbors, searches, threads)
    for slot, result in zip(slots, results):
        slot.append(result)
    return pyr


@torch.no_grad()
def neighbor_limits_from_data(
    samples: Iterable[tuple[torch.Tensor, torch.Tensor]],
    num_layers: int = 5,
    first_dl: float = 0.12,
    conv_radius: float = 2.5,
    percentile: float = 90.0,
) -> list[int]:
    """Per-layer neighbour limits: the `percentile` of the conv neighbour counts over the given samples.

    samples: (points (N, 3), lengths (B,)) batches as they will reach build_pyramid (a few are enough).
    One uncapped pyramid per sample; no calibration loop."""
    counts: list[list[np.ndarray]] = [[] for _ in range(num_layers)]
    for points, lengths in samples:
        pyr = build_pyramid(points, lengths, num_layers, first_dl, conv_radius, None)
        for layer, nb in enumerate(pyr.neighbors):
            counts[layer].append((nb < nb.new_tensor(len(pyr.points[layer]))).sum(1).cpu().numpy())
    if not counts[0]:
        raise SogmError("neighbor_limits_from_data needs at least one sample")
    return [max(1, int(np.ceil(np.percentile(np.concatenate(c), percentile)))) for c in counts]
