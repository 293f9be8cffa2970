"""Level estimated poses on the floor: a ground robot's sensor sees the floor it stands on.

Lidar odometry leaves roll and pitch errors of about a degree that vary along a session; 6 m away that moves
the floor by 10 cm, enough for other frames' rays to "see through" it, so ray tracing labels floor and
walls dynamic (in one simulated session 87 % of the annotation's dynamic SOGM cells were such artefacts,
none with the true poses given). For a robot that drives on one floor, the floor plane fitted in each
sweep fixes each pose's roll, pitch and height exactly: the pose is rotated about the sensor so that the
floor's normal is vertical and the floor lies at one height for the whole log. x, y and yaw are kept.
Frames without a clear floor take the correction of the nearest frame that has one. Logs with ramps or
several floors should keep their odometry (AnnotateConfig.level_floor = False).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

FLOOR_BANDS = (0.15, 0.05, 0.03)  # m, successive inlier bands of the plane fit (coarse start, then tight)


def floor_plane(points: np.ndarray, max_range: float = 6.0, max_tilt_deg: float = 15.0,
                min_inliers: int = 200) -> tuple[np.ndarray, float] | None:
    """The floor in one sweep's sensor frame: (unit normal n (3,) pointing up, offset d) with n . p + d = 0 on
    the floor, or None when no plane of `min_inliers` points within the last band was found.

    The start is the lowest populated height: the 5th percentile of z of the returns 0.5-max_range m away
    horizontally (people and furniture stand on the floor, nothing is seen below it); least squares on the
    points within each band of the current plane then refines it."""
    p = np.asarray(points, np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    p = p[(r > 0.5) & (r < max_range) & np.isfinite(p).all(axis=1)]
    if len(p) < min_inliers:
        return None
    n, d = np.array([0.0, 0.0, 1.0]), -float(np.percentile(p[:, 2], 5))
    for band in FLOOR_BANDS:
        near = p[np.abs(p @ n + d) < band]
        if len(near) < min_inliers:
            return None
        centre = near.mean(axis=0)
        normal = np.linalg.svd(near - centre, full_matrices=False)[2][-1]  # smallest spread: the normal
        n = normal if normal[2] > 0 else -normal
        d = -float(n @ centre)
    tilted = np.degrees(np.arccos(np.clip(n[2], -1, 1))) > max_tilt_deg
    if tilted or (np.abs(p @ n + d) < FLOOR_BANDS[-1]).sum() < min_inliers:
        return None
    return n, d


def session_floor_planes(session) -> list[tuple[np.ndarray, float] | None]:
    """floor_plane of every frame of a session (sogm.datasets.log.Session)."""
    return [floor_plane(session.read_frame(i).points) for i in range(len(session))]


def level_poses(poses: np.ndarray, planes: list[tuple[np.ndarray, float] | None],
                floor_height: float | None = None) -> tuple[np.ndarray, float, int]:
    """Poses (N, 4, 4) T_world_sensor and each frame's floor plane in its sensor frame (floor_plane, None where
    unseen) -> (levelled poses, the floor height used, frames with a floor of their own).

    The floor lies at `floor_height` (None: the median over the frames of where the given poses put it, so the
    world frame barely moves). Unchanged poses where no frame saw a floor."""
    poses = np.asarray(poses, np.float64)
    seen = [i for i, pl in enumerate(planes) if pl is not None]
    if not seen:
        return poses.copy(), float("nan") if floor_height is None else floor_height, 0
    # each seen frame: the rotation taking its floor normal (in the world) to vertical, and the floor's offset
    rots, offsets, heights = {}, {}, []
    for i in seen:
        n, d = planes[i]
        n_world = poses[i, :3, :3] @ n
        axis = np.cross(n_world, [0.0, 0.0, 1.0])
        angle = np.arctan2(np.linalg.norm(axis), n_world[2])
        rots[i] = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle)
        offsets[i] = d
        heights.append(poses[i, 2, 3] - d / n_world[2])  # where the given pose puts the floor under the sensor
    h = float(np.median(heights)) if floor_height is None else floor_height
    seen_arr = np.array(seen)
    out = poses.copy()
    for i in range(len(poses)):
        j = int(seen_arr[np.argmin(np.abs(seen_arr - i))])  # the nearest frame that saw the floor
        out[i, :3, :3] = rots[j].as_matrix() @ poses[i, :3, :3]
        out[i, 2, 3] = h + offsets[j] if j == i else poses[i, 2, 3] + (h + offsets[j] - poses[j, 2, 3])
    return out, h, len(seen)
