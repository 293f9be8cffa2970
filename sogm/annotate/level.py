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
# m: horizontal windows in which a floor is fitted; the fit that the most returns of the sweep lie on wins. Near
# the robot is where the floor it stands on is densest, but a lidar mounted high or with a narrow field of view
# sees little floor there: a VLP-16 (lowest beam -15 deg) at 1.2 m first hits it 4.5 m away, only 2 of its 16
# rings fall within 6 m, and two low boxes then outweigh them.
FLOOR_RANGES = (6.0, 12.0, 24.0)


def floor_plane(points: np.ndarray, ranges: tuple[float, ...] = FLOOR_RANGES, max_tilt_deg: float = 15.0,
                min_inliers: int = 200) -> tuple[np.ndarray, float] | None:
    """The floor in one sweep's sensor frame: (unit normal n (3,) pointing up, offset d) with n . p + d = 0 on
    the floor, or None when no plane of `min_inliers` points within the last band was found. Of the planes
    fitted within each of the horizontal `ranges`, the one with the most returns within the last band wins
    (ties: the nearest window); a plane that 10 x min_inliers returns lie on ends the search (the common case:
    floor all around the robot)."""
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    r = np.hypot(p[:, 0], p[:, 1])
    best, support = None, 0
    for max_range in ranges:
        plane = _floor_within(p[(r > 0.5) & (r < max_range)], max_tilt_deg, min_inliers)
        if plane is not None:
            on = int((np.abs(p @ plane[0] + plane[1]) < FLOOR_BANDS[-1]).sum())
            if on > support:
                best, support = plane, on
        if support >= 10 * min_inliers or max_range >= r.max(initial=0.0):
            break  # the wider windows hold the same points
    return best


def _floor_within(p: np.ndarray, max_tilt_deg: float, min_inliers: int) -> tuple[np.ndarray, float] | None:
    """floor_plane on the points of one window.

    The start is the lowest populated height: the lowest slab of the first band's width that holds min_inliers
    points (people and furniture stand on the floor, nothing is seen below it; where walls and furniture fill
    the window, the floor can be under 5 % of its points). In that slab the plane through three points with the
    most points within the last band wins (low objects in the slab, a kerb or a box, would tilt a least-squares
    fit when the floor is seen only in a narrow sector); least squares on the points within each later band of
    the current plane then refines it."""
    if len(p) < min_inliers:
        return None
    z = np.sort(p[:, 2])
    filled = np.searchsorted(z, z + FLOOR_BANDS[0]) - np.arange(len(z)) >= min_inliers
    if not filled.any():
        return None
    z0 = z[np.argmax(filled)]
    slab = p[(p[:, 2] >= z0) & (p[:, 2] <= z0 + FLOOR_BANDS[0])]
    plane = _most_supported_plane(slab, max_tilt_deg)
    if plane is None:
        return None
    n, d = plane
    for band in FLOOR_BANDS[1:]:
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


def _most_supported_plane(p: np.ndarray, max_tilt_deg: float, hypotheses: int = 64
                          ) -> tuple[np.ndarray, float] | None:
    """Among planes through 3 of the points (seeded, so deterministic), the one with the most points within
    the last band, tilted at most max_tilt_deg from horizontal. Support is counted on at most 1000 of them."""
    p = p[:: max(1, len(p) // 1000)]
    idx = np.random.default_rng(0).integers(0, len(p), (hypotheses, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-9
    normals = normals[ok] / length[ok, None]
    normals *= np.sign(normals[:, 2:3] + 1e-12)
    keep = normals[:, 2] >= np.cos(np.radians(max_tilt_deg))
    normals, offsets = normals[keep], -np.einsum("ij,ij->i", normals[keep], a[ok][keep])
    if not len(normals):
        return None
    support = (np.abs(p @ normals.T + offsets) < FLOOR_BANDS[-1]).sum(axis=0)
    best = int(np.argmax(support))
    return normals[best], float(offsets[best])


def session_floor_planes(session) -> list[tuple[np.ndarray, float] | None]:
    """floor_plane of every frame of a session (sogm.data.log.Session)."""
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
