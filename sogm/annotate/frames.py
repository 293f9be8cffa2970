"""Frames of a session placed in the world: poses at any time, motion-distortion correction."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sogm.data.log import Frame


class Trajectory:
    """T_world_sensor over time: interpolated (slerp + linear) inside, extrapolated at constant velocity
    beyond the ends (a sweep runs past its stamp, also for the last frame)."""

    def __init__(self, stamps: np.ndarray, poses: np.ndarray):
        self.stamps = np.asarray(stamps, np.float64)
        self.poses = np.asarray(poses, np.float64)
        self._slerp = Slerp(self.stamps, Rotation.from_matrix(self.poses[:, :3, :3])) if len(stamps) > 1 else None

    def at(self, t: np.ndarray) -> np.ndarray:
        """(K,) times -> (K, 4, 4)."""
        t = np.asarray(t, np.float64)
        out = np.tile(np.eye(4), (len(t), 1, 1))
        if self._slerp is None:
            out[:] = self.poses[0]
            return out
        tc = np.clip(t, self.stamps[0], self.stamps[-1])
        out[:, :3, :3] = self._slerp(tc).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(tc, self.stamps, self.poses[:, k, 3])
        for end, (a, b) in ((t < self.stamps[0], (1, 0)), (t > self.stamps[-1], (-2, -1))):
            if not end.any():
                continue
            dt = self.stamps[b] - self.stamps[a]
            alpha = (t[end] - self.stamps[b]) / dt  # in units of the end segment's duration
            rel = Rotation.from_matrix(self.poses[a, :3, :3].T @ self.poses[b, :3, :3]).as_rotvec()
            out[end, :3, :3] = self.poses[b, :3, :3] @ Rotation.from_rotvec(alpha[:, None] * rel).as_matrix()
            out[end, :3, 3] = self.poses[b, :3, 3] + alpha[:, None] * (self.poses[b, :3, 3] - self.poses[a, :3, 3])
        return out


def rotate(points: np.ndarray, rot: np.ndarray, shift: np.ndarray | None = None) -> np.ndarray:
    """points (N, 3) @ rot (3, 3) (+ shift (3,)), column by column: the same as the matrix product, but without
    BLAS, whose threads slow a (N, 3) x (3, 3) product down tenfold on a busy machine."""
    out = np.empty((len(points), 3), np.result_type(points, rot))
    for k in range(3):
        col = out[:, k]
        np.multiply(points[:, 0], rot[0, k], out=col)
        col += points[:, 1] * rot[1, k]
        col += points[:, 2] * rot[2, k]
        if shift is not None:
            col += shift[k]
    return out


def world_points(frame: Frame, pose: np.ndarray, traj: Trajectory | None, time_slices: int = 32) -> np.ndarray:
    """(N, 3) float64 world points of a frame whose stamp pose is `pose` (4, 4).

    With per-point times and a trajectory, each point is placed with the pose at its own capture time,
    the sweep cut into `time_slices` slices (millimetre error at robot speeds); one small matrix
    product per slice, on contiguous runs when the points come in time order (spinning lidars)."""
    p = frame.points.astype(np.float64)
    t = frame.time
    if traj is None or t is None or len(traj.stamps) < 2 or np.ptp(t) <= 0:
        return rotate(p, pose[:3, :3].T, pose[:3, 3])
    lo, hi = float(t.min()), float(t.max())
    edges = np.linspace(lo, hi, time_slices + 1)
    edges[-1] = np.inf
    poses = traj.at(frame.stamp + 0.5 * (edges[:-1] + np.minimum(edges[1:], hi)))
    poses = pose @ np.linalg.inv(traj.at(np.array([frame.stamp]))[0]) @ poses  # relative motion only
    order = None if np.all(np.diff(t) >= 0) else np.argsort(t, kind="stable")
    ts = t if order is None else t[order]
    cuts = np.searchsorted(ts, edges[1:-1], side="left")
    bounds = np.r_[0, cuts, len(t)]
    src = p if order is None else p[order]
    out = np.empty_like(p)
    for k in range(time_slices):
        a_, b_ = bounds[k], bounds[k + 1]
        if b_ > a_:
            out[a_:b_] = rotate(src[a_:b_], poses[k, :3, :3].T, poses[k, :3, 3])
    if order is not None:
        res = np.empty_like(out)
        res[order] = out
        return res
    return out


def to_sensor(points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 3) world -> (N, 3) in the sensor frame of `pose` (4, 4)."""
    return rotate(points_world - pose[:3, 3], pose[:3, :3])
