"""Voxel decisions from the occupancy statistics.

Within a session a voxel is
    dynamic  when it was seen free in a sizeable share of its observations (something occupied
             space that other frames of the session saw empty: people, also people standing still
             for a while, as long as the spot was seen empty before or after);
    static   when it was (almost) never seen free;
    undecided otherwise, or with too few observations.
Across sessions a static voxel of the mapping session is permanent unless another session saw it free.
"""

from __future__ import annotations

import numpy as np

from sogm.annotate.config import AnnotateConfig

UNDECIDED, STATIC, DYNAMIC = 0, 1, 2


def voxel_state(free: np.ndarray, occ: np.ndarray, cfg: AnnotateConfig) -> np.ndarray:
    """(V,) free and occupied counts -> (V,) uint8 state UNDECIDED / STATIC / DYNAMIC."""
    n = free + occ
    ratio = free / np.maximum(n, 1)
    enough = n >= cfg.min_observations
    state = np.full(len(free), UNDECIDED, np.uint8)
    state[enough & (ratio <= cfg.static_free_ratio)] = STATIC
    state[enough & (free >= cfg.min_free) & (ratio >= cfg.dynamic_free_ratio)] = DYNAMIC
    return state


def permanent_candidates(state: np.ndarray, hits: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Map-session voxels that may be permanent: static, hit in at least two frames, not ground."""
    return (state == STATIC) & (hits >= 2) & ~ground


def seen_free_elsewhere(free: np.ndarray, occ: np.ndarray, cfg: AnnotateConfig) -> np.ndarray:
    """(C,) counts from another session -> (C,) bool: that session saw the voxel empty."""
    return (free >= cfg.min_free) & (free >= cfg.permanent_free_ratio * np.maximum(free + occ, 1))
