"""Batch-aware grid subsampling of stacked point clouds: one barycentre per occupied voxel."""

from __future__ import annotations

import torch

from sogm.core.errors import SogmError
from sogm.model.kpconv.neighbors import argsort_keys, batch_index, cpu_single_thread


@torch.no_grad()
def grid_subsample(
    points: torch.Tensor,
    lengths: torch.Tensor,
    dl: float,
    features: torch.Tensor | None = None,
    labels: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Replace the points of every occupied voxel (edge dl) of each batch element by their barycentre.

    points (N, 3) float, lengths (B,) long, features (N, C) or None, labels (N,) integer or None.
    Returns points (M, 3), lengths (B,), features (M, C) (voxel means) or None, labels (M,) (voxel majority,
    ties to the smaller label) or None. Output voxels are ordered by batch element, then voxel key, so the
    result does not depend on the input order. The grid is anchored at each batch element's minimum corner,
    so translating one element translates its output.
    """
    if not isinstance(points, torch.Tensor) or not isinstance(lengths, torch.Tensor):
        raise SogmError(f"points and lengths must be tensors, got {type(points).__name__}, {type(lengths).__name__}")
    with cpu_single_thread(points.device):
        return _grid_subsample(points, lengths, dl, features, labels)


def _grid_subsample(points, lengths, dl, features, labels):
    if points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
        raise SogmError(f"points must be a float (N, 3) tensor, got {points.dtype} {tuple(points.shape)}")
    if lengths.dim() != 1 or int(lengths.sum()) != points.shape[0]:
        raise SogmError(f"lengths {tuple(lengths.shape)} must be 1-D and sum to the {points.shape[0]} points")
    if not dl > 0:
        raise SogmError(f"grid size dl must be positive, got {dl}")
    if not bool(torch.isfinite(points).all()):
        raise SogmError("points contain NaN or infinite coordinates")
    if features is not None and features.shape[0] != points.shape[0]:
        raise SogmError(f"features have {features.shape[0]} rows for {points.shape[0]} points")
    if labels is not None and labels.shape != points.shape[:1]:
        raise SogmError(f"labels have shape {tuple(labels.shape)} for {points.shape[0]} points")
    device = points.device
    lengths = lengths.to(device, torch.long)
    num_batch = len(lengths)
    if points.shape[0] == 0:
        empty_f = None if features is None else features[:0]
        empty_l = None if labels is None else labels[:0]
        return points[:0], torch.zeros_like(lengths), empty_f, empty_l

    batch = batch_index(lengths, device)
    # Per-element minimum corner: a segment min via scatter_reduce.
    corner = torch.full((num_batch, 3), float("inf"), dtype=points.dtype, device=device)
    corner = corner.scatter_reduce(0, batch[:, None].expand(-1, 3), points, reduce="amin")
    local = points - corner.index_select(0, batch)
    ijk = torch.floor(local / dl).long()
    dims = ijk.max(0).values + 1
    key = ((batch * dims[0] + ijk[:, 0]) * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = argsort_keys(key)
    _, sorted_voxel, voxel_count = torch.unique_consecutive(key.index_select(0, order), return_inverse=True,
                                                            return_counts=True)
    voxel = torch.empty_like(sorted_voxel).scatter_(0, order, sorted_voxel)  # voxel id of every input point
    num_voxels = len(voxel_count)
    inv_count = 1.0 / voxel_count.to(points.dtype)

    # Barycentres in local coordinates (better float precision far from the origin), then shifted back.
    centre = torch.zeros((num_voxels, 3), dtype=points.dtype, device=device).index_add_(0, voxel, local)
    voxel_batch = torch.zeros(num_voxels, dtype=torch.long, device=device).scatter_(0, voxel, batch)
    centre = centre * inv_count[:, None] + corner.index_select(0, voxel_batch)
    out_lengths = torch.bincount(voxel_batch, minlength=num_batch)

    out_features = None
    if features is not None:
        acc_dtype = features.dtype if features.is_floating_point() else torch.float32
        summed = torch.zeros((num_voxels,) + features.shape[1:], dtype=acc_dtype, device=device)
        summed.index_add_(0, voxel, features.to(acc_dtype))
        out_features = summed * inv_count.to(acc_dtype).view(-1, *([1] * (features.dim() - 1)))

    out_labels = None
    if labels is not None:
        out_labels = _majority(labels, voxel, num_voxels)
    return centre, out_lengths, out_features, out_labels


def _majority(labels: torch.Tensor, voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """Most frequent label per voxel, ties to the smaller label; works for any integer labels (negative too)."""
    low = labels.min()
    shifted = (labels - low).long()
    span = int(shifted.max()) + 1
    pair, pair_count = torch.unique(voxel * span + shifted, return_counts=True)
    pair_voxel, pair_label = pair // span, pair % span
    # Score orders by count, then prefers the smaller label; one amax per voxel picks the winner.
    score = pair_count * span + (span - 1 - pair_label)
    best = torch.full((num_voxels,), -1, dtype=torch.long, device=labels.device)
    best = best.scatter_reduce(0, pair_voxel, score, reduce="amax")
    return (span - 1 - best % span + low).to(labels.dtype)
