"""Sparse morphology per frame: labels of non-ground, non-permanent points are smoothed by a
neighbourhood vote (a sparse mean filter on a voxel grid), which closes small holes inside objects
(points whose voxel had no decision, e.g. a person's side right against a wall) and opens isolated pepper."""

from __future__ import annotations

import numpy as np

from sogm.annotate.voxels import ijk_to_key, key_to_ijk, lookup, voxel_keys

_OFFSETS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def vote(points: np.ndarray, score: np.ndarray, radius: float, iterations: int) -> np.ndarray:
    """Neighbourhood mean of `score` (N,) in [0, 1] (nan = undecided) over points (N, 3).

    Points are binned in cells of radius / 1.5; a cell's value is the mean over the decided points of
    its 27-cell neighbourhood (reach ~radius), iterated. Returns (N,) float, nan where nothing nearby
    is decided."""
    if len(points) == 0:
        return score.astype(np.float64)
    keys = voxel_keys(points, radius / 1.5)
    cells, inv = np.unique(keys, return_inverse=True)
    ok = np.isfinite(score)
    num = np.bincount(inv[ok], score[ok], len(cells))
    den = np.bincount(inv[ok], minlength=len(cells)).astype(np.float64)
    ijk = key_to_ijk(cells)
    nb = np.stack([lookup(cells, ijk_to_key(ijk + o)) for o in _OFFSETS], 1)  # (C, 27), -1 absent
    has = nb >= 0
    nb = np.maximum(nb, 0)
    for _ in range(iterations):
        n2 = (num[nb] * has).sum(1)
        d2 = (den[nb] * has).sum(1)
        num, den = n2, d2
    return np.where(den > 0, num / np.maximum(den, 1e-12), np.nan)[inv]
