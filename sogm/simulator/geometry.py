"""Triangle-mesh primitives for the simulator, built in one vectorised pass per batch.

Every solid is a vertical prism: a box (4 sides) or a cylinder (n sides), optionally tilted by a
rotation about a pivot (used for swinging limbs). Meshes are (V, 3) float32 vertices and
(F, 3) uint32 triangles with outward normals.
"""

from __future__ import annotations

import numpy as np


def prism_template(sides: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit prism: a regular polygon of circumradius 1 at z = 0 and z = 1.

    Returns vertices (2*sides, 3) and triangles (4*sides - 4, 3), counter-clockwise seen from outside.
    For sides == 4 the polygon is rotated so that its edges are axis-aligned and span [-1, 1].
    """
    a = 2 * np.pi * np.arange(sides) / sides + (np.pi / 4 if sides == 4 else 0.0)
    ring = np.column_stack([np.cos(a), np.sin(a)])
    if sides == 4:
        ring = ring / np.abs(ring).max()
    v = np.concatenate([np.column_stack([ring, np.zeros(sides)]), np.column_stack([ring, np.ones(sides)])])
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.column_stack([i, j, j + sides]), np.column_stack([i, j + sides, i + sides])])
    fan = np.arange(1, sides - 1)
    bottom = np.column_stack([np.zeros(sides - 2, int), fan + 1, fan])
    top = np.column_stack([np.full(sides - 2, sides), fan + sides, fan + 1 + sides])
    return v, np.concatenate([side, bottom, top]).astype(np.int64)


def prisms(centers_xy: np.ndarray, z0: np.ndarray, z1: np.ndarray, half_xy: np.ndarray, yaw: np.ndarray,
           sides: int, tilt: np.ndarray | None = None, pivot_z: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Batch of M vertical prisms -> one mesh.

    centers_xy (M, 2), z0/z1 (M,) bottom/top heights, half_xy (M, 2) half extents (radii) along the
    prism's own x/y axes, yaw (M,) rotation about z. Optional tilt (M,) rotates the prism about its own
    y axis through the point (centre, pivot_z) before the yaw (a leg swinging forward has tilt > 0).
    Returns vertices (M*2*sides, 3) float32 and triangles (M*(4*sides-4), 3) uint32.
    """
    tv, tf = prism_template(sides)
    m = len(centers_xy)
    local = np.empty((m, len(tv), 3))
    local[..., 0] = tv[None, :, 0] * half_xy[:, None, 0]
    local[..., 1] = tv[None, :, 1] * half_xy[:, None, 1]
    local[..., 2] = z0[:, None] + tv[None, :, 2] * (z1 - z0)[:, None]
    if tilt is not None:
        c, s = np.cos(tilt)[:, None], np.sin(tilt)[:, None]
        dz = local[..., 2] - pivot_z[:, None]
        x = local[..., 0].copy()
        local[..., 0] = c * x - s * dz
        local[..., 2] = pivot_z[:, None] + s * x + c * dz
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x, y = local[..., 0].copy(), local[..., 1].copy()
    local[..., 0] = c * x - s * y + centers_xy[:, None, 0]
    local[..., 1] = s * x + c * y + centers_xy[:, None, 1]
    faces = tf[None] + (np.arange(m) * len(tv))[:, None, None]
    return local.reshape(-1, 3).astype(np.float32), faces.reshape(-1, 3).astype(np.uint32)


def quad(x0: float, y0: float, x1: float, y1: float, z: float, up: bool) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal rectangle at height z facing up (a floor) or down (a ceiling)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]] if up else [[0, 2, 1], [0, 3, 2]], np.uint32)
    return v, f


def merge(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate meshes -> vertices, triangles, and the index of the source mesh of each triangle."""
    vs, fs, owner, off = [], [], [], 0
    for k, (v, f) in enumerate(meshes):
        vs.append(v)
        fs.append(f + off)
        owner.append(np.full(len(f), k, np.int32))
        off += len(v)
    if not vs:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.int32)
    return (np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.uint32),
            np.concatenate(owner))
