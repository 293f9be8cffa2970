"""Pose estimation per session with kiss-icp, when the log brings no poses.txt."""

from __future__ import annotations

import functools

import numpy as np
from tqdm import tqdm

from sogm.annotate.align import align_to_map
from sogm.annotate.frames import Trajectory, world_points
from sogm.core.errors import SogmError
from sogm.data.log import Session


def kiss_config(max_range: float, min_range: float, deskew: bool):
    from kiss_icp.config import KISSConfig

    cfg = KISSConfig()
    cfg.data.max_range = float(max_range)
    cfg.data.min_range = float(min_range)
    cfg.data.deskew = bool(deskew)
    cfg.mapping.voxel_size = float(np.clip(max_range / 100.0, 0.1, 1.0))  # kiss-icp leaves it None
    cfg.registration.max_num_threads = 1  # one session per process; parallelism is across sessions
    return cfg


# a frame spacing this many times the median is a gap: kiss-icp guesses each sweep's motion from the last one, and
# across 2 s without sweeps that guess (one sweep's motion) is metres and tens of degrees off
GAP_FACTOR = 3.0
JOIN_FRAMES = 10  # frames on each side of a gap whose clouds join the odometry before and after it
# kiss-icp starts from an empty local map and no motion, and under-reads the first seconds of motion (a 16-beam
# lidar: 0.39 m off at the first sweep, 0.11 m after 1.5 s, so ray tracing saw through walls). Once it has
# settled, the first RESTART_S seconds are registered again, backwards, against the map of the next MAP_S seconds.
RESTART_S, MAP_S = 2.0, 1.0


def odometry_gaps(stamps: np.ndarray) -> np.ndarray:
    """Indices i where the spacing stamps[i] - stamps[i - 1] is a gap (GAP_FACTOR x the median)."""
    if len(stamps) < 3:
        return np.zeros(0, int)
    spacing = np.diff(stamps)
    return np.flatnonzero(spacing > GAP_FACTOR * np.median(spacing)) + 1


@functools.lru_cache(maxsize=1)
def deskew_instant() -> float:
    """Where in a sweep (0: its first point, 1: its last) kiss-icp's deskewed cloud, and so its pose, lies.

    Probed on kiss-icp's own preprocessor, not assumed: 1.3 deskews to the last point, and taking that pose for
    the sweep's middle put every pose half a sweep late, with a yaw error that followed the turn rate (3.5 deg at
    70 deg/s): rays of misplaced sweeps cleared walls, which were labelled dynamic."""
    from kiss_icp.preprocess import get_preprocessor

    probe = np.array([[5.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    motion = np.eye(4)
    motion[0, 3] = 1.0  # 1 m along x over the sweep: a point at fraction s moves by (s - instant) m
    out = get_preprocessor(kiss_config(100.0, 0.0, True)).preprocess(probe, np.array([0.0, 1.0]), motion)
    return float(np.clip(5.0 - out[0, 0], 0.0, 1.0))


def estimate_poses(session: Session, min_range: float = 0.4, progress: bool = True,
                   motion_prior: bool = True) -> tuple[np.ndarray, list]:
    """(N, 4, 4) T_world_sensor at each frame stamp, world = the first frame's sensor frame; and one dict per
    gap in the stamps ({"stamp", "gap_s", "join_fitness"}, or "bridged_by": "odometry").

    kiss-icp deskews each sweep to one instant of it and reports the pose there (`deskew_instant`); the poses are
    moved back to the frame stamps by constant-velocity interpolation between neighbouring sweeps. Where the
    session has the robot's odometry (odometry.txt) and `motion_prior`, kiss-icp starts each sweep's registration
    and deskew from the odometry's motion instead of guessing it from the last sweep, and gaps in the stamps are
    bridged by it. Without, at a gap, odometry starts afresh and the part after the gap is joined to the part before
    by the coarse-search ICP that aligns sessions (align_to_map)."""
    from kiss_icp.kiss_icp import KissICP

    n = len(session)
    first = session.read_frame(0)
    max_range = float(session.meta.get("sensor", {}).get("max_range") or 0) or float(
        np.percentile(np.linalg.norm(first.points, axis=1), 99.5))
    have_time = first.time is not None and np.ptp(first.time) > 0
    stamps = session.stamps
    prior = session.odometry() if motion_prior else None
    prior = None if prior is None or n < 2 else Trajectory(stamps, prior)
    period = float(np.median(np.diff(stamps))) if prior is not None else 0.0  # s between sweeps
    gap_at = odometry_gaps(stamps).tolist()
    bounds = [0, n] if prior is not None else [0, *gap_at, n]
    instant = deskew_instant()
    at, poses = np.zeros(n), np.zeros((n, 4, 4))  # at: the time each pose is for
    bar = tqdm(total=n, desc=f"odometry {session.id}", disable=not progress, leave=False)
    for a, b in zip(bounds[:-1], bounds[1:]):  # the parts between gaps, each from a fresh odometry
        odo = KissICP(kiss_config(max_range, min_range, have_time))
        for i in range(a, b):
            f = first if i == 0 else session.read_frame(i)
            t = f.time.astype(np.float64) if (have_time and f.time is not None) else np.zeros(0)
            if prior is not None and i > a:
                _predict_from_odometry(odo, prior, stamps, i, period)
            odo.register_frame(f.points.astype(np.float64), t)
            poses[i] = odo.last_pose
            at[i] = f.stamp + (t.min() + instant * np.ptp(t) if len(t) else 0.0)
            bar.update()
        settled = min([g for g in gap_at if g > a] + [b])  # the start again reads contiguous sweeps only
        _register_start_again(session, poses, a, settled, kiss_config(max_range, min_range, have_time))
    bar.close()
    if not np.isfinite(poses).all():
        raise SogmError("kiss-icp diverged (non-finite pose)", session.root / "frames")
    gaps = [] if prior is None else [{"stamp": float(stamps[i]), "gap_s": float(stamps[i] - stamps[i - 1]),
                                      "bridged_by": "odometry"} for i in gap_at]
    for a, b in zip(bounds[1:-1], bounds[2:]):
        T, fit = _join(session, poses, a, b)
        poses[a:b] = T @ poses[a:b]
        gaps.append({"stamp": float(stamps[a]), "gap_s": float(stamps[a] - stamps[a - 1]), "join_fitness": fit})
    if n == 1 or not have_time:
        return poses, gaps
    return Trajectory(at, poses).at(stamps), gaps  # interpolated inside, constant velocity before the first


def _predict_from_odometry(odo, prior: Trajectory, stamps: np.ndarray, i: int, period: float) -> None:
    """Set kiss-icp up to register sweep i from the odometry: it predicts the sweep at last_pose @ last_delta and
    deskews it with last_delta, so last_delta becomes the odometry's motion over one sweep period up to stamp i,
    and last_pose is moved so that the prediction is the odometry's motion from stamp i - 1 to i (they differ
    across a gap in the stamps)."""
    before, last, now = prior.at(np.array([stamps[i] - period, stamps[i - 1], stamps[i]]))
    sweep = np.linalg.inv(before) @ now
    step = np.linalg.inv(last) @ now
    odo.last_pose = odo.last_pose @ step @ np.linalg.inv(sweep)
    odo.last_delta = sweep


def _register_start_again(session: Session, poses: np.ndarray, a: int, b: int, config) -> None:
    """Replace the poses of the first RESTART_S seconds of frames a..b-1 (one odometry run) by registering those
    sweeps backwards, from the forward pose and motion RESTART_S in, against a local map of the following MAP_S
    seconds of sweeps at their forward poses."""
    from kiss_icp.kiss_icp import KissICP

    stamps = session.stamps[a:b]
    if len(stamps) < 3:
        return
    period = float(np.median(np.diff(stamps)))
    k, m = int(round(RESTART_S / period)), max(int(round(MAP_S / period)), 2)
    if k < 1 or b - a < k + m:
        return

    def sweep(i):  # deskewed with the forward motion into sweep i (kiss-icp's own deskew would read time forwards)
        f = session.read_frame(i)
        points = f.points.astype(np.float64)
        if not config.data.deskew or f.time is None:
            return points
        motion = np.linalg.inv(poses[i - 1]) @ poses[i] if i > a else np.linalg.inv(poses[i]) @ poses[i + 1]
        return odo.preprocessor.preprocess(points, f.time.astype(np.float64), motion)

    odo = KissICP(config)
    for j in range(a + k, a + k + m):
        odo.local_map.update(odo.voxelize(sweep(j))[1], poses[j])
    odo.last_pose = poses[a + k].copy()
    odo.last_delta = np.linalg.inv(poses[a + k]) @ poses[a + k - 1]
    no_time = np.zeros(0)
    for i in range(a + k - 1, a - 1, -1):
        odo.register_frame(sweep(i), no_time)
        poses[i] = odo.last_pose


def _join(session: Session, poses: np.ndarray, a: int, b: int) -> tuple[np.ndarray, float]:
    """The transform taking frames a..b-1 (odometry started afresh at a) into the frame of the poses before a,
    from the clouds of up to JOIN_FRAMES frames on each side; and align_to_map's fitness."""
    def cloud(frames):
        return np.vstack([world_points(session.read_frame(i), poses[i], None) for i in frames])

    before, after = range(max(0, a - JOIN_FRAMES), a), range(a, min(b, a + JOIN_FRAMES))
    return align_to_map(cloud(after), poses[a, :3, 3], cloud(before), poses[before.start:a, :3, 3])
