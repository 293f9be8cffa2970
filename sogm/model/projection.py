"""3D -> 2D: max-pool point features into the SOGM grid cells around each sensor."""

from __future__ import annotations

import torch

from sogm.core.grid import GridConfig


def grid_cells(points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cell (row, col) of each point, and whether it falls inside the grid.

    Cell (r, c) has its centre at x = (c - H//2) * dl, y = (r - H//2) * dl (sogm.core.grid.GridConfig).
    points: (N, 3) in the sensor frame -> rows (N,) long, cols (N,) long, inside (N,) bool.
    """
    half = grid.size // 2
    cols = torch.round(points[:, 0] / grid.dl).long() + half
    rows = torch.round(points[:, 1] / grid.dl).long() + half
    inside = (rows >= 0) & (rows < grid.size) & (cols >= 0) & (cols < grid.size)
    return rows, cols, inside


def project_max(features: torch.Tensor, points: torch.Tensor, lengths: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Max over the features of the points in each cell; cells without points are 0.

    features: (N, C), points: (N, 3), lengths: (B,) points per sample (stacked batch) -> (B, C, H, W).
    Unlike the original we do not cap the points per cell: a max does not grow with the count, and the cap
    needs a per-cell sort we can skip.
    """
    n, c = features.shape
    h = grid.size
    batch = torch.repeat_interleave(torch.arange(len(lengths), device=features.device), lengths.to(features.device))
    rows, cols, inside = grid_cells(points, grid)
    flat = (batch * h + rows) * h + cols
    flat, feats = flat[inside], features[inside]
    out = features.new_zeros(len(lengths) * h * h, c)
    # include_self=False: a cell's max is over its points only, so negative features survive; empty cells stay 0.
    out = out.scatter_reduce(0, flat[:, None].expand(-1, c), feats, reduce="amax", include_self=False)
    return out.view(len(lengths), h, h, c).permute(0, 3, 1, 2).contiguous()

