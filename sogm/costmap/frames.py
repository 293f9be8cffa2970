"""Where the costmaps are: the SOGM grid (lidar frame) turned into costmaps in the robot's levelled base frame.

Frames (T_a_b is the pose of frame b in frame a, 4x4):
    lidar       the sensor frame of the sweeps (the log's frames, PointCloud2's frame_id). The SOGM grid is here,
                centred on the lidar at the current sweep, as the network was trained: cell (r, c) at
                x = (c - W//2) dl, y = (r - H//2) dl in the lidar's x-y plane.
    base_link   the robot frame the lidar is mounted on: T_base_lidar, the mount (meta.json, from /tf_static;
                identity where unknown, as for simulated logs and file folders, whose lidar is the robot frame).
    levelled    `base_link` levelled: its origin and heading (yaw) in the world, with roll and pitch removed,
                so that the costmap plane is horizontal. This is the costmaps' frame, named `frame_id`
                ("base_link", or the bag's base frame) in every output.
    world       the frame of the poses T_world_lidar (the annotation's world, or the odometry's `odom`).

The mount is applied here, where an SOGM becomes costmaps (`costmap_in_base`), and only here: the log keeps the
points in the lidar frame (ray tracing needs the sensor at the origin) and the network sees the lidar-centred grid
it was trained on. With T_L_lidar = level(T_world_lidar @ inv(T_base_lidar))^-1 @ T_world_lidar, a grid cell's
lidar (x, y) lies at A @ (x, y) + b in the levelled frame (A, b: T_L_lidar's x-y block and translation). The costmap
grid has the SOGM grid's size and cell, axis-aligned in the levelled frame and centred on b (the lidar's place
on the robot). Where A is the identity (a mount without yaw, a level robot: no cell moves by a quarter cell), the
SOGM is used as it is and only the origin moves by b; otherwise it is resampled (bilinear) onto that grid, and
cells that fall outside the SOGM grid are NO_INFORMATION (255). `origin` is then the corner of cell (0, 0) in the
levelled frame and `robot_pose` the levelled frame's (x, y, yaw) in the world.
"""

from __future__ import annotations

import numpy as np

from sogm.core.grid import GridConfig
from sogm.costmap.nav2 import FRAME_ID, Nav2Costmap
from sogm.costmap.risk import RiskConfig, compute_risk

RESAMPLE_TOLERANCE = 0.25  # cells: a map that moves no grid corner by more than this is taken as the identity


def yaw_of(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def level(T: np.ndarray) -> np.ndarray:
    """The pose T (4x4) with its roll and pitch removed: same origin, same heading (yaw), z up."""
    out = np.eye(4)
    c, s = np.cos(yaw_of(T)), np.sin(yaw_of(T))
    out[:2, :2] = [[c, -s], [s, c]]
    out[:3, 3] = T[:3, 3]
    return out


def session_mount(meta: dict) -> tuple[np.ndarray, str]:
    """(T_base_lidar, the base frame's name) that a session's meta.json records (sogm.importers.bags); the
    identity and FRAME_ID where it records none."""
    T = meta.get("T_base_lidar")
    base = (meta.get("frame_ids") or {}).get("base")
    if T is None:
        return np.eye(4), FRAME_ID
    return np.asarray(T, float).reshape(4, 4), base or FRAME_ID


def lidar_in_levelled_base(T_world_lidar: np.ndarray, T_base_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_L, T_L_lidar): the levelled base frame L in the world, and the lidar in L."""
    T_world_L = level(np.asarray(T_world_lidar, float) @ np.linalg.inv(T_base_lidar))
    return T_world_L, np.linalg.inv(T_world_L) @ T_world_lidar


def _plane_map(T_L_lidar: np.ndarray, size: int, dl: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """(A, b, identity): the lidar x-y plane's map into L, and whether it moves no grid corner by more than
    RESAMPLE_TOLERANCE cells apart from the shift b."""
    A, b = T_L_lidar[:2, :2], T_L_lidar[:2, 3]
    half = (size // 2) * dl
    corners = np.array([[half, half], [half, -half], [-half, half], [-half, -half]])
    moved = np.abs(corners @ (A - np.eye(2)).T).max()
    return A, b, bool(moved <= RESAMPLE_TOLERANCE * dl)


def resample_to_base(sogm: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., H, W) grids in the lidar plane -> the same grids axis-aligned in L, both centred on the lidar (the
    shift b is the caller's), bilinear; and the (H, W) mask of cells outside the source grid (set to 0)."""
    h, w = sogm.shape[-2:]
    inv = np.linalg.inv(A)  # L offset (x, y) -> lidar (x, y); arrays are indexed (row = y, col = x)
    m = np.array([[inv[1, 1], inv[1, 0]], [inv[0, 1], inv[0, 0]]])
    centre = np.array([h // 2, w // 2], float)
    rr, cc = np.mgrid[0:h, 0:w]
    src = np.einsum("ij,jhw->ihw", m, np.stack([rr, cc]).astype(float) - centre[:, None, None]) \
        + centre[:, None, None]
    outside = (src[0] < -0.5) | (src[0] > h - 0.5) | (src[1] < -0.5) | (src[1] > w - 0.5)
    # within half a cell beyond the outer cell centres: still that cell (the nearest centre)
    r, c = np.clip(src[0], 0, h - 1), np.clip(src[1], 0, w - 1)
    r0, c0 = np.minimum(np.floor(r).astype(np.int64), h - 2), np.minimum(np.floor(c).astype(np.int64), w - 2)
    fr, fc = (r - r0).astype(np.float32), (c - c0).astype(np.float32)
    flat = np.asarray(sogm, np.float32).reshape(-1, h * w)
    i00, i01 = r0 * w + c0, r0 * w + c0 + 1
    out = (flat[:, i00] * ((1 - fr) * (1 - fc)) + flat[:, i01] * ((1 - fr) * fc)
           + flat[:, i00 + w] * (fr * (1 - fc)) + flat[:, i01 + w] * (fr * fc))
    out[:, outside] = 0.0
    return np.clip(out, 0.0, 1.0).reshape(sogm.shape), outside


def sogm_in_base(sogm: np.ndarray, T_world_lidar: np.ndarray, T_base_lidar: np.ndarray | None = None,
                 dl: float = 0.12) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """One SOGM (T, 3, H, W) on the lidar-centred grid -> (the SOGM on the costmap grid of the levelled base
    frame, resampled only where the mount turns it; the (H, W) mask of its cells outside the source grid, None if
    none; the levelled frame's (x, y, yaw) in the world; b, the lidar's (x, y) in it: the grid's centre)."""
    T_base_lidar = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, float)
    T_world_L, T_L_lidar = lidar_in_levelled_base(np.asarray(T_world_lidar, float), T_base_lidar)
    A, b, identity = _plane_map(T_L_lidar, sogm.shape[-1], dl)
    unknown = None
    if not identity:
        sogm, unknown = resample_to_base(np.asarray(sogm, np.float32), A)
        unknown = unknown if unknown.any() else None
    return sogm, unknown, np.array([T_world_L[0, 3], T_world_L[1, 3], yaw_of(T_world_L)]), b


def costmap_in_base(sogm: np.ndarray, T_world_lidar: np.ndarray, T_base_lidar: np.ndarray | None = None,
                    stamp: float = 0.0, config: RiskConfig | None = None, frame_id: str = FRAME_ID,
                    grid: GridConfig | None = None) -> Nav2Costmap:
    """One SOGM (T, 3, H, W) on the lidar-centred grid, predicted at a sweep with pose T_world_lidar, -> its
    risk maps and nav2 costmaps in the levelled base frame (module docstring). T_base_lidar: the mount
    (None: the identity). grid: the SOGM's GridConfig (default: the standard one)."""
    grid = grid or GridConfig()
    sogm, unknown, pose, b = sogm_in_base(sogm, T_world_lidar, T_base_lidar, grid.dl)
    maps = compute_risk(sogm, config or RiskConfig(), grid, stamp=stamp, pose=pose)
    cm = Nav2Costmap.from_risk(maps, unknown=unknown)
    cm.origin = cm.origin + np.array([b[0], b[1], 0.0])
    cm.frame_id = frame_id
    return cm
