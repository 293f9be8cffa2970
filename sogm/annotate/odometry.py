"""Pose estimation per session with kiss-icp, when the log brings no poses.txt."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from sogm.datasets.log import Session
from sogm.errors import SogmError


def kiss_config(max_range: float, min_range: float, deskew: bool):
    from kiss_icp.config import KISSConfig

    cfg = KISSConfig()
    cfg.data.max_range = float(max_range)
    cfg.data.min_range = float(min_range)
    cfg.data.deskew = bool(deskew)
    cfg.mapping.voxel_size = float(np.clip(max_range / 100.0, 0.1, 1.0))  # kiss-icp leaves it None
    cfg.registration.max_num_threads = 1  # one session per process; parallelism is across sessions
    return cfg


def estimate_poses(session: Session, min_range: float = 0.4, progress: bool = True) -> np.ndarray:
    """(N, 4, 4) T_world_sensor at each frame stamp, world = the first frame's sensor frame.

    kiss-icp deskews each sweep to its middle time and reports that pose; the poses are moved back
    to the frame stamps by constant-velocity interpolation between neighbouring sweeps."""
    from kiss_icp.kiss_icp import KissICP

    n = len(session)
    first = session.read_frame(0)
    max_range = float(session.meta.get("sensor", {}).get("max_range") or 0) or float(
        np.percentile(np.linalg.norm(first.points, axis=1), 99.5))
    have_time = first.time is not None and np.ptp(first.time) > 0
    odo = KissICP(kiss_config(max_range, min_range, have_time))
    mids, poses = np.zeros(n), np.zeros((n, 4, 4))
    for i in tqdm(range(n), desc=f"odometry {session.id}", disable=not progress, leave=False):
        f = first if i == 0 else session.read_frame(i)
        t = f.time.astype(np.float64) if (have_time and f.time is not None) else np.zeros(0)
        odo.register_frame(f.points.astype(np.float64), t)
        poses[i] = odo.last_pose
        mids[i] = f.stamp + (0.5 * (t.min() + t.max()) if len(t) else 0.0)
    if not np.isfinite(poses).all():
        raise SogmError("kiss-icp diverged (non-finite pose)", session.root / "frames")
    if n == 1 or not have_time:
        return poses
    from sogm.annotate.frames import Trajectory

    # Constant-velocity extrapolation at the ends, interpolation inside.
    stamps = session.stamps
    out = Trajectory(mids, poses).at(stamps)
    shift = stamps - np.clip(stamps, mids[0], mids[-1])
    for end, a, b in ((shift < 0, 0, 1), (shift > 0, -2, -1)):
        if end.any():
            v = (poses[b, :3, 3] - poses[a, :3, 3]) / max(mids[b] - mids[a], 1e-6)
            out[end, :3, 3] += shift[end, None] * v
    return out
