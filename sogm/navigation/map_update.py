"""The robot's map kept up with what its lidar sees through: furniture of the mapping session that has gone since.

A prior map (sogm.navigation.prior_map) holds the furniture where it stood on the mapping day. What was added since
the lidar sees as points off the map, and the tracker takes them for obstacles; what has gone would stay in the map,
a phantom that blocks a corridor, the start or the goal. `SeenThrough` clears it, voxel by voxel as the annotation
does: a map cell of what may have moved (furniture, not walls: `PriorMap.movable_voxels`) keeps the heights of its
voxels, in 5 cm bins in the tracker's height band.
Every `every`-th sweep (while such an object is within `reach`), every `stride`-th return is a ray, sampled every
`step` m in the band up to `margin` short of the return, and a cell is seen free in that sweep where a ray crosses
one of its voxels at that voxel's height. A ray under a table top crosses none and says nothing. Every cell with a
return in the band is hit in that sweep. A map cell seen free in at least `min_free` such sweeps and more than
`ratio` times as often as hit leaves the map: the hits keep what a grazing ray of a slightly wrong pose crosses.
"""

from __future__ import annotations

import numpy as np

from sogm.tracking.perception import StaticMap


class SeenThrough:
    """Clears the cells of `static_map` (in place) that the lidar keeps seeing through. voxels (H, W, K) bool: the
    map's voxels per cell, K bins of `dz` m from z_min above the floor; z_min, z_max: the band (m) of the returns
    that count as hits."""

    def __init__(self, static_map: StaticMap, voxels: np.ndarray, z_min: float, z_max: float, dz: float = 0.05,
                 every: int = 3, stride: int = 24, step: float = 0.1, reach: float = 10.0, margin: float = 0.3,
                 min_free: int = 3, ratio: float = 3.0):
        self.map, self.voxels, self.movable = static_map, voxels, voxels.any(2)
        self.z_min, self.z_max, self.dz = z_min, z_max, dz
        self.every, self.stride, self.step, self.reach, self.margin = every, stride, step, reach, margin
        self.min_free, self.ratio = min_free, ratio
        self.free = np.zeros(static_map.occupied.shape, np.int32)
        self.hit = np.zeros(static_map.occupied.shape, np.int32)
        self.sweeps = 0
        self.cleared = 0  # cells cleared so far

    def _ij(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map columns, rows and an on-the-map mask of world points (N, 2)."""
        m = self.map
        h, w = m.occupied.shape
        ij = np.rint((xy - m.origin) / m.resolution).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        return ij[:, 0], ij[:, 1], ok

    def update(self, points_sensor: np.ndarray, T_world_sensor: np.ndarray) -> bool:
        """One sweep (sensor frame) at the pose the robot believes; True where it cleared cells. Only every
        `every`-th sweep is read, and only while something that may have gone is within reach."""
        self.sweeps += 1
        if (self.sweeps - 1) % self.every:
            return False
        live = np.argwhere(self.map.occupied & self.movable)  # what may still have gone
        if not len(live) or np.hypot(*(live[:, ::-1] * self.map.resolution + self.map.origin
                                       - T_world_sensor[:2, 3]).T).min() > self.reach:
            return False
        p = points_sensor @ T_world_sensor[:3, :3].T + T_world_sensor[:3, 3]
        band = p[(p[:, 2] > self.z_min) & (p[:, 2] < self.z_max)]
        i, j, ok = self._ij(band[:, :2])
        hit = np.zeros(self.map.occupied.shape, bool)
        hit[j[ok], i[ok]] = True
        self.hit += hit
        self.free += self._seen_free(p[::self.stride], T_world_sensor[:3, 3])
        gone = self.map.occupied & (self.free >= self.min_free) & (self.free > self.ratio * self.hit)
        if not gone.any():
            return False
        self.map.occupied[gone] = False
        self.map._dist = None  # its distance field is stale
        self.cleared += int(gone.sum())
        return True

    def _seen_free(self, returns: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """(H, W) bool: the map cells whose voxels the rays from `origin` to `returns` (N, 3) cross, short of them."""
        d = (returns - origin).astype(np.float32)
        r = np.linalg.norm(d, axis=1)
        keep = r > self.margin
        u, length = d[keep] / r[keep, None], np.minimum(r[keep] - self.margin, self.reach)
        # only where the ray is in the height band: s between where it enters and leaves it
        uz = np.where(np.abs(u[:, 2]) < 1e-6, 1e-6, u[:, 2])
        a, b = (self.z_min - origin[2]) / uz, (self.z_max - origin[2]) / uz
        first, last = np.maximum(np.minimum(a, b), 0.0), np.minimum(np.maximum(a, b), length)
        s = np.arange(0.0, self.reach, self.step, dtype=np.float32)
        along = (s[None, :] >= first[:, None]) & (s[None, :] < last[:, None])  # (R, S)
        rows, steps = np.nonzero(along)
        q = origin.astype(np.float32) + s[steps, None] * u[rows]  # (M, 3) samples on the rays, in the band
        i, j, ok = self._ij(q[:, :2])
        k = ((q[:, 2] - self.z_min) / self.dz).astype(np.int64)
        ok &= k < self.voxels.shape[2]
        i, j, k = i[ok], j[ok], k[ok]
        crossed = self.voxels[j, i, k] & self.map.occupied[j, i]
        free = np.zeros(self.map.occupied.shape, bool)
        free[j[crossed], i[crossed]] = True
        return free
