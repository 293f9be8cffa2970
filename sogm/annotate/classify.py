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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sogm.annotate.config import AnnotateConfig
from sogm.annotate.voxels import ijk_to_key, key_to_ijk, lookup

UNDECIDED, STATIC, DYNAMIC = 0, 1, 2


def voxel_state(free: np.ndarray, occ: np.ndarray, cfg: AnnotateConfig, volume: np.ndarray | None = None
                ) -> np.ndarray:
    """(V,) free and occupied counts -> (V,) uint8 state UNDECIDED / STATIC / DYNAMIC.

    volume (V,) bool: voxels traced without an incidence angle (their neighbourhood fills a volume,
    occupancy.tracing_normals); with nothing to protect them from being cleared at grazing incidence, they are
    dynamic only when seen free in cfg.volume_free_ratio of their observations (a person's path is seen free in
    most of them, clutter cleared by a beam that grazes it or by pose error in a few)."""
    n = free + occ
    ratio = free / np.maximum(n, 1)
    enough = n >= cfg.min_observations
    state = np.full(len(free), UNDECIDED, np.uint8)
    state[enough & (ratio <= cfg.static_free_ratio)] = STATIC
    need = cfg.dynamic_free_ratio if volume is None else np.where(volume, cfg.volume_free_ratio,
                                                                    cfg.dynamic_free_ratio)
    state[enough & (free >= cfg.min_free) & (ratio >= need)] = DYNAMIC
    return state


def permanent_candidates(state: np.ndarray, hits: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """Map-session voxels that may be permanent: static, hit in at least two frames, not ground."""
    return (state == STATIC) & (hits >= 2) & ~ground


def seen_free_elsewhere(free: np.ndarray, occ: np.ndarray, cfg: AnnotateConfig) -> np.ndarray:
    """(C,) counts from another session -> (C,) bool: that session saw the voxel empty."""
    return (free >= cfg.min_free) & (free >= cfg.permanent_free_ratio * np.maximum(free + occ, 1))


def components(keys: np.ndarray) -> np.ndarray:
    """(V,) component id of each voxel (sorted keys (V,)), 26-neighbourhood connectivity."""

    n = len(keys)
    if n == 0:
        return np.zeros(0, np.int64)
    ijk = key_to_ijk(keys)
    offs = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                     if (a, b, c) > (0, 0, 0)])  # 13 forward neighbours: each edge once
    rows, cols = [], []
    for o in offs:
        j = lookup(keys, ijk_to_key(ijk + o))
        rows.append(np.flatnonzero(j >= 0))
        cols.append(j[j >= 0])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    return connected_components(g, directed=False)[1].astype(np.int64)


def low_small_objects(comp: np.ndarray, points: np.ndarray, ground_height: np.ndarray, max_height: float,
                      max_extent: float, probes_per_object: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components (voxel component ids (V,), centroids (V, 3), ground height under each (V,)) whose top is
    lower than `max_height` above the ground and whose bounding-box diagonal is below `max_extent`:
    furniture-like, if their top is real. A wall seen only from close by also looks low (the beams
    did not reach its top), so each such object gets probe points 0.25 m above its top voxels; the
    object is free-standing only if other frames saw those probes free.

    Returns (flag per voxel (V,) bool, probe points (Q, 3), component id per probe (Q,))."""
    if len(comp) == 0:
        return np.zeros(0, bool), np.zeros((0, 3)), np.zeros(0, np.int64)
    order = np.argsort(comp, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(comp[order]) != 0])

    def red(f, a):
        return f.reduceat(a[order], starts)

    h = points[:, 2] - ground_height
    top = red(np.maximum, h)
    dx = red(np.maximum, points[:, 0]) - red(np.minimum, points[:, 0])
    dy = red(np.maximum, points[:, 1]) - red(np.minimum, points[:, 1])
    ids = comp[order][starts]
    small = np.zeros(comp.max() + 1, bool)
    small[ids[(top < max_height) & (np.hypot(dx, dy) < max_extent)]] = True
    top_of = np.zeros(comp.max() + 1)
    top_of[ids] = top
    # Probe the voxels near each small object's top (at most probes_per_object, spread evenly).
    near_top = small[comp] & (h >= top_of[comp] - 0.15)
    idx = np.flatnonzero(near_top)
    idx = idx[np.argsort(comp[idx], kind="stable")]
    c = comp[idx]
    first = np.searchsorted(c, c)
    rank = np.arange(len(c)) - first
    count = np.bincount(c, minlength=comp.max() + 1)[c]
    step = np.maximum(count // probes_per_object, 1)
    pick = idx[(rank % step == 0) & (rank // step < probes_per_object)]
    probes = points[pick] + np.array([0.0, 0.0, 0.25])
    return small[comp], probes, comp[pick]
