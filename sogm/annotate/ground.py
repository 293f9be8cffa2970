"""Ground model: a height grid of the lowest near-horizontal surface, robust to ramps and thresholds.

Each cell takes a low percentile of the heights of near-horizontal session voxels; cells that sit
far above their neighbourhood (table tops, beds, shelves with no visible floor beneath) are rejected
and refilled from their neighbours, so a ramp or a door sill stays ground while furniture does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class GroundModel:
    origin: np.ndarray  # (2,) world x, y of cell (0, 0)'s corner
    cell: float
    height: np.ndarray  # (H, W) float32 ground z per cell, nan where unknown

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) ground height (nearest known cell; the grid is filled everywhere once fitted)."""
        ij = np.floor((xy - self.origin) / self.cell).astype(np.int64)
        i = np.clip(ij[:, 0], 0, self.height.shape[0] - 1)
        j = np.clip(ij[:, 1], 0, self.height.shape[1] - 1)
        return self.height[i, j]

    def is_ground(self, pts: np.ndarray, band: float, flat: np.ndarray | None = None,
                  tight: float = 0.0) -> np.ndarray:
        """(N, 3) -> (N,) bool: at most `band` above the ground (anything below it is ground too).

        With `flat` (N,) bool (a near-horizontal local surface), non-flat points (the foot of a wall,
        a chair leg, a person's shoe) are ground only within `tight` of it."""
        h = pts[:, 2] - self.height_at(pts[:, :2])
        if flat is None:
            return h <= band
        return (h <= tight) | ((h <= band) & flat)

    def to_arrays(self) -> dict:
        return {"ground_origin": self.origin, "ground_cell": np.array(self.cell), "ground_height": self.height}

    @classmethod
    def from_arrays(cls, d) -> "GroundModel":
        return cls(np.asarray(d["ground_origin"]), float(d["ground_cell"]), np.asarray(d["ground_height"]))


def _window_percentile(a: np.ndarray, size: int, q: float) -> np.ndarray:
    """Nan-aware q-th percentile over a size x size window around each cell."""
    pad = size // 2
    w = np.lib.stride_tricks.sliding_window_view(np.pad(a, pad, constant_values=np.nan), (size, size))
    w = w.reshape(*a.shape, -1)
    w = np.sort(np.where(np.isfinite(w), w, np.inf), axis=-1)  # nan -> inf sorts them last
    n = np.isfinite(w).sum(-1)
    pick = np.clip(np.round((n - 1) * q / 100.0).astype(np.int64), 0, w.shape[-1] - 1)
    out = np.take_along_axis(w, pick[..., None], -1)[..., 0].astype(np.float32)
    return np.where(n > 0, out, np.nan)


def fit_ground(centroids: np.ndarray, normals: np.ndarray, cell: float, max_step: float,
               normal_deg: float, sensor_z: np.ndarray) -> GroundModel:
    """Fit the grid to voxel centroids (V, 3) with unit normals (V, 3).

    `sensor_z` are the sensor heights of the session (the ground is below the sensor)."""
    lo = centroids[:, :2].min(0) - cell
    hw = np.floor((centroids[:, :2].max(0) + cell - lo) / cell).astype(np.int64) + 1
    flat = np.abs(normals[:, 2]) >= np.cos(np.radians(normal_deg))
    below_sensor = centroids[:, 2] < np.max(sensor_z) - 0.2
    c = centroids[flat & below_sensor]
    height = np.full(hw, np.nan, np.float32)
    if len(c) == 0:  # no horizontal surface at all: everything is ground-free
        height[:] = -np.inf
        return GroundModel(lo, cell, height)
    ij = np.floor((c[:, :2] - lo) / cell).astype(np.int64)
    lin = ij[:, 0] * hw[1] + ij[:, 1]
    # Per cell: a low percentile (robust to points below the floor: reflections, noise).
    order = np.lexsort((c[:, 2], lin))
    lin_s, z_s = lin[order], c[order, 2]
    starts = np.flatnonzero(np.r_[True, lin_s[1:] != lin_s[:-1]])
    counts = np.diff(np.r_[starts, len(lin_s)])
    pick = starts + (counts * 0.1).astype(np.int64)
    height.reshape(-1)[lin_s[pick]] = z_s[pick]
    # Reject cells far above their neighbourhood's lower part (furniture tops); iterate as outliers go.
    for _ in range(3):
        known = np.isfinite(height)
        ref = _window_percentile(height, 5, 30)
        bad = known & (height > ref + max_step)
        if not bad.any():
            break
        height[bad] = np.nan
    # Fill unknown cells from the nearest known cell.
    known = np.isfinite(height)
    if not known.all():
        _, (ii, jj) = ndimage.distance_transform_edt(~known, return_indices=True)
        height = height[ii, jj]
    return GroundModel(lo, cell, height.astype(np.float32))
