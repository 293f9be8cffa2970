"""Align a run session's odometry frame to the mapping session's world frame (Open3D ICP).

ICP needs a start near the answer, so candidates come from a coarse search: yaw every 15 deg about
the run's start, placed at the run's own start and on a 1 m grid within `reach` (3 m) of the map trajectory (a
run is assumed to start near where the mapping session went: a dock, a door, a corridor it crossed; a run that
started 2 m beside the map's path, with only the path's own points as places, found no candidate within ICP's
reach and was labelled 45 % dynamic); each is scored by the share of
probe points with a map point nearby. Candidates are scored and refined on vertical structure only (floors and
ceilings fit at any yaw and would swamp the score); the winner is finished by ICP on all points, which also
settles height, roll and pitch.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _pcd(points: np.ndarray, voxel: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=20))
    return pc


def _vertical(pc):
    """The points of a cloud on near-vertical surfaces (|n_z| < 0.5)."""
    n = np.asarray(pc.normals)
    return pc.select_by_index(np.flatnonzero(np.abs(n[:, 2]) < 0.5))


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _places_near(positions: np.ndarray, spacing: float, reach: float) -> np.ndarray:
    """(P, 3) one place per `spacing` grid cell within `reach` of the positions (K, 3), at their height."""
    r = int(np.ceil(reach / spacing))
    g = np.arange(-r, r + 1) * spacing
    disk = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    disk = disk[np.hypot(disk[:, 0], disk[:, 1]) <= reach + 1e-9]
    around = positions[:, None, :].repeat(len(disk), 1)
    around[..., :2] += disk[None]
    around = around.reshape(-1, 3)
    keep = np.unique(np.floor(around[:, :2] / spacing).astype(np.int64), axis=0, return_index=True)[1]
    return around[np.sort(keep)]


def align_to_map(source: np.ndarray, source_start: np.ndarray, target: np.ndarray, target_positions: np.ndarray,
                 voxel: float = 0.2, yaw_step_deg: float = 15.0, n_refine: int = 4,
                 spacing: float = 1.0, reach: float = 3.0) -> tuple[np.ndarray, float]:
    """Transform T (4, 4) mapping source (odometry frame) points (N, 3) onto target (world) points (M, 3).

    `source_start` (3,) is the run's first sensor position, `target_positions` (K, 3) the map trajectory.
    Returns (T, fitness): fitness is the share of the source's vertical-structure points within
    1.5 voxels of the target's after alignment."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src_all, tgt_all = _pcd(source, voxel), _pcd(target, voxel)
    src, tgt = _vertical(src_all), _vertical(tgt_all)
    s_pts, t_pts = np.asarray(src.points), np.asarray(tgt.points)
    if len(s_pts) < 10 or len(t_pts) < 10:
        return np.eye(4), 0.0
    tree = cKDTree(t_pts)
    rng = np.random.default_rng(0)
    probe = s_pts[rng.choice(len(s_pts), min(len(s_pts), 400), replace=False)]
    places = np.vstack([source_start[None], _places_near(target_positions[:, :3], spacing, reach)])
    yaws = np.radians(np.arange(0, 360, yaw_step_deg))
    cands = np.tile(np.eye(4), (1 + len(places) * len(yaws), 1, 1))
    for k, yaw in enumerate(yaws):
        R = _rz(yaw)[:3, :3]
        sl = slice(1 + k * len(places), 1 + (k + 1) * len(places))
        cands[sl, :3, :3] = R
        cands[sl, :3, 3] = places - R @ source_start
    score = np.zeros(len(cands))
    for c0 in range(0, len(cands), 256):  # chunks bound the memory
        cc = cands[c0:c0 + 256]
        moved = np.einsum("cij,nj->cni", cc[:, :3, :3], probe) + cc[:, None, :3, 3]
        d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=2 * voxel)
        score[c0:c0 + 256] = (d.reshape(len(cc), -1) < 2 * voxel).mean(1)
    score[0] += 1e-3  # prefer no change on ties (already aligned logs, static lidars)
    order = list(np.argsort(-score, kind="stable")[:n_refine])
    best_T, best_fit, best_rmse = np.eye(4), -1.0, np.inf
    for c in order:
        T = cands[c]
        for dist in (6 * voxel, 3 * voxel, 1.5 * voxel):
            T = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=30)).transformation
        ev = reg.evaluate_registration(src, tgt, 1.5 * voxel, T)
        if ev.fitness > best_fit + 1e-6 or (abs(ev.fitness - best_fit) <= 1e-6 and ev.inlier_rmse < best_rmse):
            best_T, best_fit, best_rmse = np.asarray(T).copy(), float(ev.fitness), float(ev.inlier_rmse)
    best_T = reg.registration_icp(src_all, tgt_all, 1.5 * voxel, best_T, reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(max_iteration=30)).transformation
    return np.asarray(best_T).copy(), best_fit
