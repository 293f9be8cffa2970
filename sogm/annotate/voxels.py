"""Sparse voxel sets: integer keys packed in int64, sorted, looked up with searchsorted."""

from __future__ import annotations

import numpy as np

_BITS = 21  # 2^21 cells per axis: +-104 km at 0.1 m
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """(N, 3) metres -> (N,) int64 keys of the voxels containing them."""
    ijk = np.floor(np.asarray(points, np.float64) / size).astype(np.int64) + _OFF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def key_to_ijk(keys: np.ndarray) -> np.ndarray:
    """(N,) keys -> (N, 3) integer voxel indices."""
    keys = np.asarray(keys, np.int64)
    return np.column_stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK]) - _OFF


def ijk_to_key(ijk: np.ndarray) -> np.ndarray:
    ijk = np.asarray(ijk, np.int64) + _OFF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def lookup(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Index of each key in `sorted_keys` (sorted, unique), or -1 where absent. (M,) -> (M,) int64."""
    if len(sorted_keys) == 0:
        return np.full(len(keys), -1, np.int64)
    idx = np.searchsorted(sorted_keys, keys)
    idx = np.minimum(idx, len(sorted_keys) - 1)
    return np.where(sorted_keys[idx] == keys, idx, -1)


def dilate(keys: np.ndarray, radius: int = 1) -> np.ndarray:
    """Sorted unique keys of all voxels within `radius` cells (Chebyshev) of `keys`."""
    if len(keys) == 0:
        return np.asarray(keys, np.int64)
    r = np.arange(-radius, radius + 1)
    offs = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    ijk = key_to_ijk(keys)
    return np.unique(ijk_to_key((ijk[:, None, :] + offs[None]).reshape(-1, 3)))


def near(sorted_keys: np.ndarray, keys: np.ndarray, radius: int = 1) -> np.ndarray:
    """(M,) bool: a voxel of `sorted_keys` (sorted, unique) lies within `radius` cells (Chebyshev) of each key;
    the same as lookup(dilate(sorted_keys, radius), keys) >= 0, without building the dilated set."""
    out = np.zeros(len(keys), bool)
    if len(sorted_keys) == 0 or len(keys) == 0:
        return out
    r = np.arange(-radius, radius + 1)
    ijk = key_to_ijk(keys)
    for o in np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3):
        todo = np.flatnonzero(~out)
        out[todo] = lookup(sorted_keys, ijk_to_key(ijk[todo] + o)) >= 0
    return out


class VoxelAccumulator:
    """Accumulates points of many frames into voxels: centroid and the number of frames that hit each voxel.

    Frames are merged in batches so memory stays proportional to the number of occupied voxels.
    """

    def __init__(self, size: float, batch: int = 32):
        self.size = size
        self.batch = batch
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.keys = np.zeros(0, np.int64)
        self.sums = np.zeros((0, 3), np.float64)
        self.npoints = np.zeros(0, np.int64)
        self.nframes = np.zeros(0, np.int64)

    def add(self, points: np.ndarray) -> None:
        """Add one frame's (N, 3) world points."""
        keys = voxel_keys(points, self.size)
        uk, inv, cnt = np.unique(keys, return_inverse=True, return_counts=True)
        sums = np.column_stack([np.bincount(inv, points[:, d], len(uk)) for d in range(3)])
        self._pending.append((uk, sums, cnt))
        if len(self._pending) >= self.batch:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys] + [p[0] for p in self._pending])
        sums = np.concatenate([self.sums] + [p[1] for p in self._pending])
        npts = np.concatenate([self.npoints] + [p[2] for p in self._pending])
        nfr = np.concatenate([self.nframes] + [np.ones(len(p[0]), np.int64) for p in self._pending])
        self._pending = []
        uk, inv = np.unique(keys, return_inverse=True)
        self.keys = uk
        self.sums = np.column_stack([np.bincount(inv, sums[:, d], len(uk)) for d in range(3)])
        self.npoints = np.bincount(inv, npts, len(uk)).astype(np.int64)
        self.nframes = np.bincount(inv, nfr, len(uk)).astype(np.int64)

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keys (V,), centroids (V, 3) float64, frames hitting each voxel (V,))."""
        self._merge()
        return self.keys, self.sums / np.maximum(self.npoints, 1)[:, None], self.nframes
