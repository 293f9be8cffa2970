"""Frames of a session placed in the world: poses at any time, motion-distortion correction."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sogm.datasets.log import Frame


class Trajectory:
    """T_world_sensor over time, interpolated (slerp + linear) and clamped at the ends."""

    def __init__(self, stamps: np.ndarray, poses: np.ndarray):
        self.stamps = np.asarray(stamps, np.float64)
        self.poses = np.asarray(poses, np.float64)
        self._slerp = Slerp(self.stamps, Rotation.from_matrix(self.poses[:, :3, :3])) if len(stamps) > 1 else None

    def at(self, t: np.ndarray) -> np.ndarray:
        """(K,) times -> (K, 4, 4)."""
        t = np.clip(np.asarray(t, np.float64), self.stamps[0], self.stamps[-1])
        out = np.tile(np.eye(4), (len(t), 1, 1))
        if self._slerp is None:
            out[:] = self.poses[0]
            return out
        out[:, :3, :3] = self._slerp(t).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(t, self.stamps, self.poses[:, k, 3])
        return out


def world_points(frame: Frame, pose: np.ndarray, traj: Trajectory | None, time_bins: int = 16) -> np.ndarray:
    """(N, 3) float64 world points of a frame whose stamp pose is `pose` (4, 4).

    With per-point times and a trajectory, each point is placed with the pose at its own capture time
    (times quantised into `time_bins` slices, enough for sub-centimetre error at robot speeds)."""
    p = frame.points.astype(np.float64)
    t = frame.time
    if traj is None or t is None or len(traj.stamps) < 2 or np.ptp(t) <= 0:
        return p @ pose[:3, :3].T + pose[:3, 3]
    lo, hi = float(t.min()), float(t.max())
    k = np.minimum(((t - lo) / (hi - lo) * time_bins).astype(np.int64), time_bins - 1)
    centres = lo + (np.arange(time_bins) + 0.5) * (hi - lo) / time_bins
    poses = traj.at(frame.stamp + centres)
    # Re-anchor to the given stamp pose so that the correction is purely relative motion.
    poses = pose @ np.linalg.inv(traj.at(np.array([frame.stamp]))[0]) @ poses
    return np.einsum("nij,nj->ni", poses[k, :3, :3], p) + poses[k, :3, 3]


def to_sensor(points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) world -> (N, 3) in the sensor frame of `pose` (4, 4)."""
    return (points_world - pose[:3, 3]) @ pose[:3, :3]
