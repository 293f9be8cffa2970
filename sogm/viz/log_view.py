"""Rerun recordings of a log: points per frame in the world frame coloured by label, the robot
trajectory and pedestrians, on the `stamp` and `frame` timelines. Headless (file sink only).

Entity tree (per session id SID):
    world                      annotation context: class id -> label name and colour
    world/SID/points           frame points, class_ids = labels (annotation if present, else gt)
    world/SID/disagreement     points where annotation and gt labels differ (both must exist)
    world/SID/robot            current sensor pose (Transform3D) + its axes
    world/SID/trajectory       static line through all shown poses
    world/SID/pedestrians      gt agent cylinders (simulated logs only)
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.classes import LABEL_COLORS, LABEL_NAMES
from sogm.core.errors import SogmError
from sogm.core.io import atomic_path
from sogm.data.log import Log, Session, load_labels

DISAGREE_COLOR = (255, 0, 255)
POINT_RADIUS = 0.03


@dataclass
class SessionPoses:
    poses: np.ndarray  # (F, 4, 4) T_world_sensor
    source: str  # which file they came from, or "none (sensor frame)"


def session_poses(log: Log, session: Session) -> SessionPoses:
    """Poses for the viewer: annotation/<id>/poses.txt, else the log's poses.txt, else gt/poses.txt,
    else identity (points stay in the sensor frame)."""
    for path in (log.annotation_dir / session.id / "poses.txt", session.root / "poses.txt",
                 session.root / "gt" / "poses.txt"):
        if path.is_file():
            return SessionPoses(session.poses_from_file(path), str(path))
    return SessionPoses(np.tile(np.eye(4), (len(session), 1, 1)), "none (sensor frame)")


def frame_labels(log: Log, session: Session, i: int, n_points: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(annotation labels, gt labels) of frame i, each (N,) uint8 or None."""
    session.stamps
    name = session.frame_path(i).stem
    ann = load_labels(log.annotation_dir / session.id / "labels" / f"{name}.npy", n_points)
    gt = load_labels(session.root / "gt" / "labels" / f"{name}.npy", n_points)
    return ann, gt


@dataclass
class Agents:
    """Pedestrian tracks from gt/agents.npz: t (T,), xy (T, A, 2), present (T, A), radius (A,), height (A,)."""

    t: np.ndarray
    xy: np.ndarray
    present: np.ndarray
    radius: np.ndarray
    height: np.ndarray

    def at(self, stamp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (K, 3), radii (K,), heights (K,) of the agents present at the nearest track time."""
        k = int(np.clip(np.searchsorted(self.t, stamp), 0, len(self.t) - 1))
        if k > 0 and abs(self.t[k - 1] - stamp) <= abs(self.t[k] - stamp):
            k -= 1
        m = self.present[k]
        centres = np.column_stack([self.xy[k, m], self.height[m] / 2])
        return centres, self.radius[m], self.height[m]


def load_agents(session: Session) -> Agents | None:
    path = session.root / "gt" / "agents.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in ("t", "xy", "present", "radius", "height") if k in z}
    except (ValueError, OSError, EOFError) as e:
        raise SogmError(f"corrupt agents file: {e}", path) from None
    missing = {"t", "xy", "present", "radius", "height"} - set(d)
    if missing:
        raise SogmError(f"agents file lacks {', '.join(sorted(missing))}", path)
    t, xy, present = d["t"].astype(np.float64), d["xy"].astype(np.float64), d["present"].astype(bool)
    n_agents = xy.shape[1] if xy.ndim == 3 else -1
    if xy.ndim != 3 or xy.shape[0] != len(t) or xy.shape[2] != 2 or present.shape != xy.shape[:2] or len(t) == 0:
        raise SogmError(f"agents file shapes disagree: t {t.shape}, xy {xy.shape}, present {present.shape}", path)
    radius = np.broadcast_to(d["radius"].astype(np.float64), (n_agents,))
    height = np.broadcast_to(d["height"].astype(np.float64), (n_agents,))
    return Agents(t, xy, present, radius, height)


def _set_time(rec, stamp: float, frame: int) -> None:
    rec.set_time("frame", sequence=frame)
    if stamp > 1e8:  # epoch seconds
        rec.set_time("stamp", timestamp=stamp)
    else:
        rec.set_time("stamp", duration=stamp)


def log_label_context(rec, path: str = "world") -> None:
    """Annotation context so that class_ids render with sogm.core.classes colours and names."""
    import rerun as rr

    rec.log(path, rr.AnnotationContext([(int(k), LABEL_NAMES[int(k)], LABEL_COLORS[k]) for k in LABEL_COLORS]),
            static=True)
    rec.log(path, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def log_session(rec, log: Log, session_id: str, max_frames: int | None = None, prefix: str = "world",
                progress: bool = True) -> dict:
    """Log one session into an open rerun RecordingStream; returns what was shown.

    Frames are evenly subsampled to at most `max_frames`. Logs the label colours under `prefix`
    too (static; repeating it for several sessions is harmless).
    """
    import rerun as rr

    log_label_context(rec, prefix)
    session = log.session(session_id)
    n = len(session)
    idx = np.arange(n) if not max_frames or max_frames >= n else \
        np.unique(np.linspace(0, n - 1, max_frames).round().astype(int))
    poses = session_poses(log, session)
    agents = load_agents(session)
    base = f"{prefix}/{session.id}"
    positions = poses.poses[:, :3, 3]  # the whole path, even when frames are subsampled
    rec.log(f"{base}/trajectory", rr.LineStrips3D([positions], colors=[(255, 200, 0)], radii=0.03), static=True)
    rec.log(f"{base}/robot/axes", rr.Arrows3D(vectors=np.eye(3) * 0.5, colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]),
            static=True)  # in the robot frame, moved by the robot's Transform3D
    shown = {"session": session.id, "frames": len(idx), "poses": poses.source, "labels": set(), "points": 0,
             "disagreements": 0, "pedestrians": agents is not None}
    for i in tqdm(idx, desc=f"view {session.id}", unit="frame", leave=False, disable=not progress):
        frame = session.read_frame(int(i))
        _set_time(rec, frame.stamp, int(i))
        T = poses.poses[i]
        world = frame.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        ann, gt = frame_labels(log, session, int(i), len(frame))
        labels = ann if ann is not None else gt
        if labels is not None:
            shown["labels"].add("annotation" if ann is not None else "gt")
            rec.log(f"{base}/points", rr.Points3D(world, class_ids=labels, radii=POINT_RADIUS))
        else:
            rec.log(f"{base}/points", rr.Points3D(world, colors=[(200, 200, 200)], radii=POINT_RADIUS))
        if ann is not None and gt is not None:
            diff = ann != gt
            shown["disagreements"] += int(diff.sum())
            rec.log(f"{base}/disagreement", rr.Points3D(world[diff], colors=[DISAGREE_COLOR], radii=2 * POINT_RADIUS))
        rec.log(f"{base}/robot", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if agents is not None:
            centres, radii, heights = agents.at(frame.stamp)
            rec.log(f"{base}/pedestrians", rr.Cylinders3D(lengths=heights, radii=radii, centers=centres,
                                                          colors=[LABEL_COLORS[4]]))
        shown["points"] += len(frame)
    shown["labels"] = sorted(shown["labels"]) or ["none"]
    return shown


def write_recording(log_root: str | Path, out: str | Path, session_ids: list[str] | None = None,
                    max_frames: int | None = None, extra: list | None = None) -> list[dict]:
    """Write an .rrd recording of the log (all sessions unless given) atomically; returns log_session's dicts.

    `extra`: callables `fn(rec, log)` that log more layers into the same recording (e.g. SOGMs of a
    trained run) before it is closed; an error in one leaves no recording behind."""
    import rerun as rr

    log = Log(log_root)
    ids = session_ids or log.session_ids()
    if not ids:
        raise SogmError("log has no sessions", log.root / "sessions")
    for sid in ids:
        log.session(sid)  # unknown id -> SogmError before anything is written
    out = Path(out)
    shown = []
    rec_id = uuid.uuid5(uuid.NAMESPACE_URL, str(log.root.resolve()))  # same log -> same recording id
    with atomic_path(out) as tmp:
        rec = rr.RecordingStream("sogm", recording_id=rec_id)
        rec.set_log_time_enabled(False)  # only the log's own timelines: same log -> same timelines
        rec.save(tmp)
        try:
            for sid in ids:
                shown.append(log_session(rec, log, sid, max_frames))
            for fn in extra or ():
                fn(rec, log)
            rec.flush()
        finally:
            rec.disconnect()
        if tmp.stat().st_size == 0:
            raise SogmError("rerun wrote an empty recording", out)
    return shown
