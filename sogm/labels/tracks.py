"""Tracked velocities: the network's memory of how the things around it have been moving.

Three sweeps show a walker move ~2 cells; the navigator's constant-velocity tracker (sogm.tracking.perception)
reads seconds of motion from clusters of points it follows over every sweep. A run with grid.track_velocity
gets that tracker's output as two more 2D input grids: the velocity (vx, vy) in m/s, in the current sensor
frame, that each point of the current sweep inherits from its track (zero while the track is young or slow),
averaged per cell.

Which points are tracked: those off the static map, as the navigator does, so that what a sweep's tracks say
comes from that sweep and the ones before it. In a labelled session the map is the permanent structure and
the ground; every other point in the blocking height band (PerceptionConfig.z_min .. z_max above the floor) is
tracked, furniture and people alike (furniture stands still, and its tracks stay slow). The per-point
"dynamic" label is not used: it is decided from the whole session, the future included. Training and evaluation
run the same tracker frame by frame over the session and cache the result per session
(log/sogm/<session>/<source>/tracks.npz, rebuilt when the labels, the poses or the tracker's settings change).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
from tqdm import tqdm

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.core.io import atomic_path
from sogm.data.log import Log
from sogm.labels.sogm_labels import cache_dir, source_fingerprint, source_labels, source_poses
from sogm.tracking.perception import PerceptionConfig, Tracker, robot_xy_to_cells, track_clusters

TRACKS_FILE = "tracks.npz"
MAP_LABELS = (Label.GROUND, Label.PERMANENT)  # the static map; every other point in the height band is tracked


class SweepTracker:
    """The tracker fed one sweep at a time: world xy of the points to track -> their velocities."""

    def __init__(self, cfg: PerceptionConfig | None = None):
        self.cfg = cfg or PerceptionConfig()
        self.tracker = Tracker(self.cfg)

    def update(self, xy_world: np.ndarray, dt: float) -> np.ndarray:
        """(N, 2) world xy of this sweep's points -> (N, 2) world velocity of each (its track's, 0 if not moving)."""
        labels, _, tracks = track_clusters(xy_world, self.tracker, dt)
        v = self.tracker.velocities(tracks)
        return v[labels] if len(labels) else np.zeros((0, 2))


def velocity_grid(xy_sensor: np.ndarray, v_sensor: np.ndarray, grid: GridConfig,
                  xy_map: np.ndarray | None = None) -> np.ndarray:
    """(2, H, W) float32: the mean (vx, vy) of the points in each cell, 0 where none (cells as merge_window's).

    xy_sensor, v_sensor: (N, 2) positions and velocities in the current sensor frame. xy_map: an augmentation
    (sogm.labels.samples.augmentation_matrix), applied to positions and velocities alike."""
    h = grid.size
    xy = np.asarray(xy_sensor, np.float64).reshape(-1, 2)
    v = np.asarray(v_sensor, np.float64).reshape(-1, 2)
    if len(xy) != len(v):
        raise SogmError(f"{len(xy)} tracked points but {len(v)} velocities")
    if xy_map is not None:
        xy, v = xy @ np.asarray(xy_map).T, v @ np.asarray(xy_map).T
    rows, cols, inside = robot_xy_to_cells(xy, grid)
    cell = rows[inside] * h + cols[inside]
    n = np.bincount(cell, minlength=h * h)
    out = np.zeros((2, h * h), np.float32)
    for d in range(2):
        out[d] = np.bincount(cell, v[inside, d], minlength=h * h) / np.maximum(n, 1)
    return out.reshape(2, h, h)


def sensor_velocity_grid(xy_world: np.ndarray, v_world: np.ndarray, T_world_sensor: np.ndarray, grid: GridConfig,
                         xy_map: np.ndarray | None = None) -> np.ndarray:
    """velocity_grid of world-frame tracked points, seen from the sensor at T_world_sensor (4, 4)."""
    R, t = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    p = np.column_stack([np.asarray(xy_world, float).reshape(-1, 2), np.full(len(xy_world), t[2])])
    vel = np.column_stack([np.asarray(v_world, float).reshape(-1, 2), np.zeros(len(v_world))])
    # world -> sensor: R^T (p - t), the points taken at the sensor's height; velocities only rotate (the tracks
    # are in the world, so the sensor's own motion is already out of them)
    return velocity_grid(((p - t) @ R)[:, :2], (vel @ R)[:, :2], grid, xy_map)


def _tracks_file(log: Log, session_id: str, source: str):
    return cache_dir(log, session_id, source) / TRACKS_FILE


def build_tracks(log: Log, session_id: str, source: str = "annotation", cfg: PerceptionConfig | None = None,
                 progress: bool = False) -> dict:
    """Track the points off the static map of every frame of a session; cache and return
    {"offsets": (F + 1,), "xy": (M, 2) world, "v": (M, 2) world velocity, "fingerprint": str}.

    Frame i's points are xy[offsets[i]:offsets[i + 1]] (one per 0.06 m cell, to keep the file small)."""
    cfg = cfg or PerceptionConfig()
    fingerprint = f"{source_fingerprint(log, session_id, source)} off-map {[int(v) for v in MAP_LABELS]} {asdict(cfg)}"
    path = _tracks_file(log, session_id, source)
    if path.exists():
        try:
            with np.load(path) as z:
                have = {k: z[k] for k in z.files}
            if str(have["fingerprint"]) == fingerprint:
                return {**have, "fingerprint": fingerprint}
        except (OSError, ValueError, KeyError):
            pass  # unreadable or from other labels: rebuilt below
    session = log.session(session_id)
    stamps, poses = session.stamps, source_poses(log, session_id, source)
    if len(poses) != len(stamps):
        raise SogmError(f"{len(poses)} poses for {len(stamps)} frames", session.root)
    tracker = SweepTracker(cfg)
    offsets, xys, vs = [0], [], []
    frames = range(len(stamps))
    if progress:
        frames = tqdm(frames, desc=f"tracks {log.root.name}/{session_id}", leave=False)
    for i in frames:
        frame = session.read_frame(i)
        labels = source_labels(log, session_id, i, source, session)
        if len(labels) != len(frame):
            raise SogmError(f"{len(labels)} labels for {len(frame)} points", session.frame_path(i))
        p = frame.points.astype(np.float64) @ poses[i][:3, :3].T + poses[i][:3, 3]
        p = p[~np.isin(labels, np.asarray(MAP_LABELS, labels.dtype)) & (p[:, 2] > cfg.z_min) & (p[:, 2] < cfg.z_max)]
        dt = stamps[i] - stamps[i - 1] if i else 0.1
        v = tracker.update(p[:, :2], dt)
        _, first = np.unique(np.floor(p[:, :2] / 0.06).astype(np.int64), axis=0, return_index=True)
        xys.append(p[first, :2].astype(np.float32))
        vs.append(v[first].astype(np.float32))
        offsets.append(offsets[-1] + len(first))
    out = {"offsets": np.asarray(offsets, np.int64), "xy": np.concatenate(xys).reshape(-1, 2),
           "v": np.concatenate(vs).reshape(-1, 2)}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **out, fingerprint=np.array(fingerprint))
    return {**out, "fingerprint": fingerprint}


def session_tracks(log: Log, session_id: str, poses: str) -> dict:
    """build_tracks for a session whose frames are merged with `poses` (annotation | gt | log): the tracks live
    in the world of a labelled source, so the log's own poses.txt cannot serve."""
    if poses == "log":
        raise SogmError("this run reads tracked velocities, which are tracked on labelled points: use --poses "
                        "annotation (or gt)", log.session(session_id).root)
    return build_tracks(log, session_id, poses)


def frame_tracks(tracks: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(xy, v) world arrays of frame i of a build_tracks result."""
    a, b = int(tracks["offsets"][i]), int(tracks["offsets"][i + 1])
    return tracks["xy"][a:b], tracks["v"][a:b]
