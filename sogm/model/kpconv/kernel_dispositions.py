"""Kernel point dispositions: one point at the centre, the others spread by repulsion, found deterministically.

The optimised dispositions are shipped as sogm/kpconv/kernels/k{K}_d{D}.npy; other (K, D) are generated on
first use (about a second) and cached under $SOGM_CACHE or ~/.cache/sogm/kernels, never in the working directory.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from sogm.core.errors import SogmError
from sogm.core.io import save_npy

SHIPPED_DIR = Path(__file__).with_name("kernels")
# The outer points end on a shell at this fraction of the convolution radius (original KPConv: ~0.66).
SHELL_RATIO = 0.66


def cache_dir() -> Path:
    root = os.environ.get("SOGM_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "sogm") / "kernels"


def optimise_kernel_points(num_points: int, dimension: int = 3, steps: int = 2000, seed: int = 0) -> np.ndarray:
    """(K, D) float32: point 0 fixed at the centre, the others minimising a 1/d repulsion energy (between
    themselves and from the centre) by projected gradient descent inside the unit ball, then scaled so the
    farthest sits at SHELL_RATIO. Deterministic: fixed seed, float64 numpy, fixed step schedule."""
    if num_points < 1 or dimension not in (2, 3):
        raise SogmError(f"need K >= 1 kernel points in 2 or 3 dimensions, got K={num_points}, D={dimension}")
    if num_points == 1:
        return np.zeros((1, dimension), dtype=np.float32)
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(num_points, dimension))
    pts *= 0.5 / np.linalg.norm(pts, axis=1, keepdims=True)
    pts[0] = 0.0
    for step in range(steps):
        diff = pts[:, None, :] - pts[None, :, :]
        dist = np.sqrt((diff**2).sum(-1)) + np.eye(num_points)
        force = (diff / dist[..., None] ** 3).sum(1)  # minus the energy gradient
        force[0] = 0.0
        # Step size decays so the points settle; capped per point so close pairs do not jump.
        lr = 0.05 * (1.0 - step / steps) + 1e-4
        norm = np.linalg.norm(force, axis=1, keepdims=True)
        pts += lr * force / np.maximum(norm, 1.0)
        pts /= np.maximum(np.linalg.norm(pts, axis=1, keepdims=True), 1.0)
    pts *= SHELL_RATIO / np.linalg.norm(pts, axis=1).max()
    return pts.astype(np.float32)


@lru_cache(maxsize=None)
def _load(num_points: int, dimension: int) -> np.ndarray:
    name = f"k{num_points}_d{dimension}.npy"
    for folder in (SHIPPED_DIR, cache_dir()):
        if (folder / name).is_file():
            return np.load(folder / name)
    pts = optimise_kernel_points(num_points, dimension)
    save_npy(cache_dir() / name, pts)
    return pts


def kernel_points(K: int, dimension: int = 3) -> torch.Tensor:
    """(K, dimension) float32 kernel points in units of the convolution radius (centre first, shell at 0.66)."""
    return torch.from_numpy(_load(int(K), int(dimension)).copy())
