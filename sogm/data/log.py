"""The on-disk log layout, written and read by this one module.

<root>/sessions/<session-id>/
    meta.json             sensor description, role ("map" or "run"), source
    frames/<stamp>.ply    points in the sensor frame: x y z (float32), time (float32, s since stamp),
                          ring (uint16), intensity (float32); time/ring/intensity are optional
    poses.txt             optional, TUM, T_world_sensor at each frame stamp
    odometry.txt          optional, TUM, T_odom_sensor at each frame stamp: the robot's odometry (a bag's /tf
                          or /odom), the annotation's motion prior where there is no poses.txt
    gt/                   simulator truth, never read by the pipeline:
        labels/<stamp>.npy  uint8 per point (sogm.core.classes.Label), index-aligned with the frame
        poses.txt           true T_world_sensor
        agents.npz          pedestrian tracks (see sogm.simulator)
Stamps are float64 seconds; a frame's file name is its stamp with 6 decimals.

Bad sweeps: a frame file that cannot be read as a frame (0 points, truncated or corrupt, NaN coordinates) is left
out of its session, which then reads as if that sweep had not been recorded (a gap in the stamps); the session
lists it in `skipped` and prints a warning once per process. A session with more than MAX_BAD_SHARE of its sweeps
bad is an error naming it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import save_npy, write_json
from sogm.data.ply import read_ply, write_ply
from sogm.data.poses import read_tum, write_tum

logger = logging.getLogger(__name__)

ROLES = ("map", "run")
MAX_BAD_SHARE = 0.5  # a session with more of its sweeps empty or unreadable than this is refused
_CHECKED: dict[tuple, tuple[str | None, int]] = {}  # (path, size, mtime, inode) -> (problem or None, content crc)
_WARNED: set = set()  # (session root, skipped files) already warned about in this process


def stamp_name(stamp: float) -> str:
    return f"{stamp:.6f}"


@dataclass
class Frame:
    """One lidar sweep in the sensor frame. Optional fields are None when the source lacks them."""

    stamp: float
    points: np.ndarray  # (N, 3) float32
    time: np.ndarray | None = None  # (N,) float32, seconds relative to `stamp`
    ring: np.ndarray | None = None  # (N,) uint16
    intensity: np.ndarray | None = None  # (N,) float32

    def __len__(self) -> int:
        return len(self.points)

    def validate(self, where: str | Path | None = None) -> "Frame":
        """Raise SogmError unless shapes agree, the frame is non-empty and all values are finite."""
        p = self.points
        if p.ndim != 2 or p.shape[1] != 3:
            raise SogmError(f"points have shape {p.shape}, expected (N, 3)", where)
        if len(p) == 0:
            raise SogmError("empty frame (0 points)", where)
        if not np.isfinite(p).all():
            bad = int((~np.isfinite(p).all(1)).sum())
            raise SogmError(f"{bad} of {len(p)} points have NaN or inf coordinates", where)
        for name in ("time", "ring", "intensity"):
            a = getattr(self, name)
            if a is not None and a.shape != (len(p),):
                raise SogmError(f"field {name!r} has shape {a.shape}, expected ({len(p)},)", where)
            if a is not None and name != "ring" and not np.isfinite(a).all():
                raise SogmError(f"field {name!r} contains NaN or inf", where)
        if not np.isfinite(self.stamp):
            raise SogmError("frame stamp is not finite", where)
        return self


def write_frame(path: str | Path, frame: Frame) -> None:
    frame.validate(path)
    fields = {"x": frame.points[:, 0].astype(np.float32), "y": frame.points[:, 1].astype(np.float32),
              "z": frame.points[:, 2].astype(np.float32)}
    if frame.time is not None:
        fields["time"] = frame.time.astype(np.float32)
    if frame.ring is not None:
        fields["ring"] = frame.ring.astype(np.uint16)
    if frame.intensity is not None:
        fields["intensity"] = frame.intensity.astype(np.float32)
    write_ply(path, fields)


def read_frame(path: str | Path, stamp: float | None = None) -> Frame:
    path = Path(path)
    f = read_ply(path)
    missing = [k for k in ("x", "y", "z") if k not in f]
    if missing:
        raise SogmError(f"missing point field(s) {', '.join(missing)}", path)
    if stamp is None:
        try:
            stamp = float(path.stem)
        except ValueError:
            raise SogmError("frame file name is not a stamp", path) from None
    opt = lambda k, t: f[k].astype(t) if k in f else None  # noqa: E731
    frame = Frame(stamp, np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float32),
                  opt("time", np.float32), opt("ring", np.uint16), opt("intensity", np.float32))
    return frame.validate(path)


def check_frame(path: str | Path, stamp: float) -> tuple[str | None, int]:
    """Whether a frame file reads as a valid frame -> (None, a CRC of its contents) or (the problem, 0).

    Remembered per process by the file's size, modification time and inode, so that a session's frame list costs
    one read of every frame per process."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as e:
        return f"cannot read: {e.strerror}", 0
    key = (str(path), st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in _CHECKED:
        try:
            f = read_frame(path, stamp)
        except SogmError as e:
            _CHECKED[key] = (e.problem, 0)
        else:
            crc = 0
            for a in (f.points, f.time, f.ring, f.intensity):
                crc = zlib.crc32(b"-" if a is None else np.ascontiguousarray(a).tobytes(), crc)
            _CHECKED[key] = (None, crc)
    return _CHECKED[key]


def load_labels(path: str | Path, n_points: int | None = None) -> np.ndarray | None:
    """(N,) uint8 per-point labels from a .npy file, None when it does not exist; SogmError if corrupt
    or (given n_points) not one label per point."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        labels = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise SogmError(f"corrupt label file: {e}", path) from None
    if labels.ndim != 1 or not np.issubdtype(labels.dtype, np.integer):
        raise SogmError(f"labels must be a 1-D integer array, got {labels.dtype} {labels.shape}", path)
    if n_points is not None and len(labels) != n_points:
        raise SogmError(f"has {len(labels)} labels for a frame of {n_points} points", path)
    return labels.astype(np.uint8, copy=False)


class Session:
    """One session of a log: a directory of frames, its meta.json, optional poses and gt."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.id = self.root.name
        self._stamps: np.ndarray | None = None
        self._names: list[str] = []
        self._crcs: list[int] = []
        self._skipped: list[tuple[str, str]] = []

    # ---- reading -------------------------------------------------------------------------
    @property
    def meta(self) -> dict:
        p = self.root / "meta.json"
        if not p.exists():
            raise SogmError("session has no meta.json", p)
        try:
            meta = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise SogmError(f"corrupt JSON: {e}", p) from None
        if not isinstance(meta, dict):
            raise SogmError("meta.json must hold a JSON object", p)
        if meta.get("role") not in ROLES:
            raise SogmError(f"meta.json 'role' must be one of {ROLES}, got {meta.get('role')!r}", p)
        return meta

    @property
    def role(self) -> str:
        return self.meta["role"]

    @property
    def stamps(self) -> np.ndarray:
        """Stamps of the readable frames, sorted (float64); bad sweeps are left out (see `skipped`)."""
        if self._stamps is None:
            d = self.root / "frames"
            if not d.is_dir():
                raise SogmError("session has no frames/ directory", d)
            pairs = []
            for p in d.glob("*.ply"):
                if p.name.startswith("."):  # hidden: a temporary of an interrupted write, or a copy's metadata
                    continue
                try:
                    pairs.append((float(p.stem), p.stem))
                except ValueError:
                    raise SogmError("frame file name is not a stamp", p) from None
            if not pairs:
                raise SogmError("session has no frames", d)
            pairs.sort()
            dup = [a for a, b in zip(pairs, pairs[1:]) if a[0] == b[0]]
            if dup:
                raise SogmError(f"two frame files have stamp {dup[0][0]:.6f}", d / f"{dup[0][1]}.ply")
            checks = [check_frame(d / f"{n}.ply", t) for t, n in pairs]
            self._skipped = [(f"{n}.ply", c[0]) for (_, n), c in zip(pairs, checks) if c[0] is not None]
            if len(self._skipped) > MAX_BAD_SHARE * len(pairs):
                name, problem = self._skipped[0]
                raise SogmError(f"session {self.id!r}: {len(self._skipped)} of {len(pairs)} sweeps are empty or "
                                f"unreadable (first {name}: {problem})", d)
            good = [(p, c[1]) for p, c in zip(pairs, checks) if c[0] is None]
            self._stamps = np.array([t for (t, _), _ in good])
            self._names = [n for (_, n), _ in good]
            self._crcs = [c for _, c in good]
            self._warn_skipped(len(pairs))
        return self._stamps

    @property
    def skipped(self) -> list[tuple[str, str]]:
        """(file name, problem) of every frame file left out of the session as unreadable, in stamp order."""
        self.stamps
        return list(self._skipped)

    def fingerprint(self) -> str:
        """A hash of the frames the session holds (names and contents of the readable ones): it changes when frames
        are added, removed or changed, not when an unreadable one is removed."""
        h = hashlib.sha1()
        self.stamps
        for name, crc in zip(self._names, self._crcs):
            h.update(f"{name} {crc:08x}\n".encode())
        return h.hexdigest()

    def _warn_skipped(self, n_files: int) -> None:
        """One warning per process (the main one: a pool's workers would repeat it) for the sweeps left out."""
        key = (str(self.root.resolve()), tuple(self._skipped))
        if not self._skipped or key in _WARNED or multiprocessing.parent_process() is not None:
            return
        _WARNED.add(key)
        listed = "; ".join(f"{n}: {p}" for n, p in self._skipped[:3]) + ("; ..." if len(self._skipped) > 3 else "")
        logger.warning(f"session {self.id!r} ({self.root}): skipped {len(self._skipped)} of {n_files} sweeps, empty "
                       f"or unreadable ({listed})")

    def frame_path(self, i: int) -> Path:
        self.stamps
        return self.root / "frames" / f"{self._names[i]}.ply"

    def read_frame(self, i: int) -> Frame:
        """The i-th frame (in stamp order)."""
        return read_frame(self.frame_path(i), float(self.stamps[i]))

    def __len__(self) -> int:
        return len(self.stamps)

    def poses(self) -> np.ndarray | None:
        """(N, 4, 4) T_world_sensor for every frame, or None when the log has no poses.txt."""
        p = self.root / "poses.txt"
        return self._poses_for_frames(p) if p.exists() else None

    def odometry(self) -> np.ndarray | None:
        """(N, 4, 4) T_odom_sensor for every frame from the robot's odometry (odometry.txt), or None. Not poses to
        map with (odometry drifts): the annotation's kiss-icp reads it as its motion prior."""
        p = self.root / "odometry.txt"
        return self._poses_for_frames(p) if p.exists() else None

    def gt_poses(self) -> np.ndarray | None:
        p = self.root / "gt" / "poses.txt"
        return self._poses_for_frames(p) if p.exists() else None

    def poses_from_file(self, path: str | Path) -> np.ndarray:
        """(N, 4, 4) poses for every frame from any TUM file (e.g. annotation/<id>/poses.txt)."""
        return self._poses_for_frames(Path(path))

    def _poses_for_frames(self, path: Path) -> np.ndarray:
        stamps, poses = read_tum(path)
        idx = np.searchsorted(stamps, self.stamps)
        idx = np.clip(idx, 0, len(stamps) - 1)
        prev = np.clip(idx - 1, 0, len(stamps) - 1)
        idx = np.where(np.abs(stamps[prev] - self.stamps) < np.abs(stamps[idx] - self.stamps), prev, idx)
        off = np.abs(stamps[idx] - self.stamps)
        if np.any(off > 1e-4):
            k = int(np.argmax(off > 1e-4))
            raise SogmError(f"no pose for frame stamp {self.stamps[k]:.6f} "
                            f"({int((off > 1e-4).sum())} of {len(self)} frames have no pose)", path)
        return poses[idx]

    def gt_labels(self, i: int) -> np.ndarray | None:
        """(N,) uint8 true labels of the i-th frame, or None when the session has none."""
        self.stamps  # refresh the file names
        return load_labels(self.root / "gt" / "labels" / f"{self._names[i]}.npy")

    def has_gt(self) -> bool:
        return (self.root / "gt").is_dir()

    # ---- writing -------------------------------------------------------------------------
    def write_meta(self, meta: dict) -> None:
        if meta.get("role") not in ROLES:
            raise SogmError(f"meta 'role' must be one of {ROLES}, got {meta.get('role')!r}", self.root)
        write_json(self.root / "meta.json", meta)

    def write_frame(self, frame: Frame) -> Path:
        p = self.root / "frames" / f"{stamp_name(frame.stamp)}.ply"
        write_frame(p, frame)
        self._stamps = None
        return p

    def write_poses(self, stamps: np.ndarray, poses: np.ndarray, gt: bool = False) -> None:
        write_tum(self.root / ("gt/poses.txt" if gt else "poses.txt"), stamps, poses)

    def write_odometry(self, stamps: np.ndarray, poses: np.ndarray) -> None:
        write_tum(self.root / "odometry.txt", stamps, poses)

    def write_gt_labels(self, stamp: float, labels: np.ndarray) -> None:
        save_npy(self.root / "gt" / "labels" / f"{stamp_name(stamp)}.npy", np.asarray(labels, np.uint8))


class Log:
    """A log root holding sessions/<id>/..., plus the derived folders annotation/ and sogm/."""

    def __init__(self, root: str | Path, create: bool = False):
        self.root = Path(root)
        if create:
            (self.root / "sessions").mkdir(parents=True, exist_ok=True)
        elif not (self.root / "sessions").is_dir():
            raise SogmError("not a sogm log (no sessions/ directory)", self.root)

    def session_ids(self) -> list[str]:
        return sorted(p.name for p in (self.root / "sessions").iterdir() if p.is_dir() and not p.name.startswith("."))

    def session(self, session_id: str) -> Session:
        p = self.root / "sessions" / session_id
        if not p.is_dir():
            raise SogmError(f"no session {session_id!r} (have: {', '.join(self.session_ids()) or 'none'})", p)
        return Session(p)

    def sessions(self) -> list[Session]:
        return [self.session(s) for s in self.session_ids()]

    def session_key(self, session_id: str) -> str:
        """The name that picks this log's session and no other log's: LOG/ID (see select)."""
        return f"{self.root.resolve()}/{session_id}"

    @staticmethod
    def short_name(chosen: str) -> str:
        """A session as Log.select reads it, for printing: "ID", or "logname/ID" for a LOG/ID key."""
        return f"{Path(chosen).parent.name}/{Path(chosen).name}" if "/" in str(chosen) else str(chosen)

    def select(self, chosen) -> list[str]:
        """This log's session ids picked by `chosen`: an "ID" picks that session of every log (simulated logs
        all have s00_map, s01_run, ...), a "LOG/ID" only that log's (session_key)."""
        have = self.session_ids()
        mine = {self.session_key(s) for s in have}
        picked = set()
        for c in chosen:
            c = str(c)
            if "/" not in c:
                picked.add(c)
            elif str(Path(c).parent.resolve() / Path(c).name) in mine:
                picked.add(Path(c).name)
        return [s for s in have if s in picked]

    def new_session(self, session_id: str, meta: dict) -> Session:
        s = Session(self.root / "sessions" / session_id)
        s.root.mkdir(parents=True, exist_ok=True)
        s.write_meta(meta)
        return s

    def map_session(self) -> Session:
        """The mapping session: the one with role 'map', else the first session."""
        sessions = self.sessions()
        if not sessions:
            raise SogmError("log has no sessions", self.root / "sessions")
        for s in sessions:
            if s.role == "map":
                return s
        return sessions[0]

    @property
    def annotation_dir(self) -> Path:
        return self.root / "annotation"

    @property
    def sogm_dir(self) -> Path:
        return self.root / "sogm"
