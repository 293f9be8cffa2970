"""Align a run session's odometry frame to the mapping session's world frame (Open3D ICP).

ICP needs a start near the answer, so candidates come from a coarse search: yaw every 30 deg about
the run's start, placed at the map trajectory's positions; each candidate is scored by the share of
source points with a target point within 0.3 m, the best few are refined by point-to-plane ICP,
coarse to fine, and the best fitness wins.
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


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def align_to_map(source: np.ndarray, source_start: np.ndarray, target: np.ndarray, target_positions: np.ndarray,
                 voxel: float = 0.15, yaw_step_deg: float = 30.0, n_refine: int = 6) -> tuple[np.ndarray, float]:
    """Transform T (4, 4) mapping source (odometry frame) points (N, 3) onto target (world) points (M, 3).

    `source_start` (3,) is the run's first sensor position, `target_positions` (K, 3) the map trajectory.
    Returns (T, fitness): fitness is the share of source points within 2 voxels of the target after ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, tgt = _pcd(source, voxel), _pcd(target, voxel)
    s_pts, t_pts = np.asarray(src.points), np.asarray(tgt.points)
    tree = cKDTree(t_pts)
    rng = np.random.default_rng(0)
    probe = s_pts[rng.choice(len(s_pts), min(len(s_pts), 1500), replace=False)]
    # Candidate starts: identity first, then every yaw at every ~2 m of the map trajectory.
    pos = target_positions[:, :3]
    keep = np.unique(np.floor(pos / 2.0).astype(np.int64), axis=0, return_index=True)[1]
    places = np.vstack([source_start[None], pos[np.sort(keep)]])
    cands = [np.eye(4)]
    for p in places:
        for yaw in np.radians(np.arange(0, 360, yaw_step_deg)):
            T = _rz(yaw)
            T[:3, 3] = p - T[:3, :3] @ source_start
            cands.append(T)
    cands = np.array(cands)
    moved = np.einsum("cij,nj->cni", cands[:, :3, :3], probe) + cands[:, None, :3, 3]
    d, _ = tree.query(moved.reshape(-1, 3), distance_upper_bound=0.3)
    score = (d.reshape(len(cands), -1) < 0.3).mean(1)
    score[0] += 1e-3  # prefer no change on ties (already aligned logs, static lidars)
    best_T, best_fit, best_rmse = np.eye(4), -1.0, np.inf
    for c in np.argsort(-score, kind="stable")[:n_refine]:
        T = cands[c]
        for dist in (8 * voxel, 4 * voxel, 2 * voxel):
            T = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=30)).transformation
        ev = reg.evaluate_registration(src, tgt, 2 * voxel, T)
        if ev.fitness > best_fit + 1e-6 or (abs(ev.fitness - best_fit) <= 1e-6 and ev.inlier_rmse < best_rmse):
            best_T, best_fit, best_rmse = np.asarray(T).copy(), float(ev.fitness), float(ev.inlier_rmse)
    return best_T, best_fit
