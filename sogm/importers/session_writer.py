"""Write one SessionSource into a log: atomic per frame, resumable, and the session appears whole.

A new session is built in `<log>/.import/<id>/` and renamed to `<log>/sessions/<id>/` only once
every frame, the poses and meta.json are written, so a failed import leaves no session that looks
complete. Rerunning the same import skips frames that are already written (in the staging folder
or in the finished session).

A source may keep raw fields beside its frames (`SessionSource.aside`; range images keep their extra channels,
such as labels, and each point's pixel): `import/<stamp>.npz` in the session, one array per field, index-aligned
with the frame's points. It is written before its frame, so a written frame always has it.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.io import remove_stale_temporaries, save_npz, write_json
from sogm.data.log import Log, Session, read_frame, stamp_name, write_frame
from sogm.importers.fields import fields_to_frame
from sogm.importers.files import SessionSource
from sogm.importers.poses_in import POSE_GAP, PoseSource

_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass
class ImportSummary:
    session_id: str
    path: Path
    source: str
    format: str = ""
    read: int = 0  # frames (files or messages) in the source
    written: int = 0
    already: int = 0  # already written by an earlier run
    empty: int = 0  # skipped: no point with a return
    duplicate: int = 0  # skipped: repeated stamp
    out_of_order: int = 0
    points: int = 0
    dropped: int = 0  # points without a return removed
    fields: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)  # raw fields kept beside the frames (import/<stamp>.npz)
    poses: str = "none"
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        n = self.written + self.already
        out = [f"read {self.source} ({self.format}): {self.read} frames",
               f"wrote {self.path}: {n} frames ({self.written} new, {self.already} already there), "
               f"{self.points} points, fields {' '.join(self.fields) or 'x y z'}, poses: {self.poses}"]
        skipped = [f"{self.empty} clouds without a return"] if self.empty else []
        skipped += [f"{self.duplicate} repeated stamps"] if self.duplicate else []
        if skipped:
            out.append("skipped " + ", ".join(skipped))
        if self.dropped:
            out.append(f"dropped {self.dropped} points without a return (non-finite, at the origin or range 0)")
        if self.kept:
            out.append(f"kept {' '.join(self.kept)} per point in {self.path / 'import'}/<stamp>.npz")
        if self.out_of_order:
            out.append(f"{self.out_of_order} frames arrived out of stamp order (stored in stamp order)")
        return out + [f"warning: {w}" for w in self.warnings]


def check_session_id(session_id: str) -> str:
    if not _ID.match(session_id):
        raise SogmError(f"session id {session_id!r} must be letters, digits, '.', '_' or '-'")
    return session_id


def safe_id(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-")
    return s or "session"


def aside_path(session_root: Path, name: str) -> Path:
    """Where the raw fields kept beside frame `name` (its stamp_name) are: import/<stamp>.npz."""
    return Path(session_root) / "import" / f"{name}.npz"


def _sensor_stats(session_root: Path, names: list[str], stamps: np.ndarray) -> dict:
    """Describe the sensor from a few frames: rings, vertical field of view, max range, rate."""
    pick = np.unique(np.linspace(0, len(names) - 1, min(10, len(names))).astype(int))
    frames = [read_frame(session_root / "frames" / f"{names[i]}.ply", float(stamps[i])) for i in pick]
    pts = np.concatenate([f.points for f in frames]).astype(np.float64)
    rng = np.linalg.norm(pts, axis=1)
    elev = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
    stats = {"max_range": round(float(rng.max()), 3),
             "vfov_deg": [round(float(np.percentile(elev, 0.1)), 2),
                                  round(float(np.percentile(elev, 99.9)), 2)],
             "rate_hz": round(float(1.0 / np.median(np.diff(stamps))), 3) if len(stamps) > 1 else None,
             "rings": None}
    if all(f.ring is not None for f in frames):
        stats["rings"] = int(max(int(f.ring.max()) for f in frames) + 1)
    return stats


def _work_folder(log: Log, src: SessionSource, session_id: str) -> Path:
    """Where the session's frames are written: the finished session when adding to it, else a staging folder
    (resumed if a killed import of the same source left one) that is renamed into place at the end."""
    final = log.root / "sessions" / session_id
    staging = log.root / ".import" / session_id
    identity = {"source": src.source, "format": src.format}
    if (final / "meta.json").is_file():
        meta = Session(final).meta
        if meta.get("source") != src.source:
            raise SogmError(f"session {session_id!r} was imported from {meta.get('source')!r}; "
                            "choose another --session-id", final)
        return final
    if final.exists():
        raise SogmError("exists but is not a complete session (no meta.json); remove it or choose another "
                        "--session-id", final)
    for sub in ("frames", "import"):  # resuming: a killed import can leave a half-written frame
        if (staging / sub).is_dir():
            remove_stale_temporaries(staging / sub)
    ident_path = staging / "import.json"
    if ident_path.is_file() and json.loads(ident_path.read_text()) != identity:
        raise SogmError(f"an unfinished import of another source is in {staging}; remove it to start over",
                        staging)
    write_json(ident_path, identity)
    return staging


def _write_frames(src: SessionSource, work: Path, summary: ImportSummary) -> tuple[list, list, list, set]:
    """Convert and write every frame not yet written (a bad one is skipped and counted) -> the kept frames'
    names, stamps and source indices, in arrival order, and the optional fields they have."""
    names, stamps, indices, fields = [], [], [], set()
    seen: set[str] = set()
    field_notes: dict[str, int] = {}  # what was made of implausible fields, and in how many frames
    last = -np.inf
    bar = tqdm(src.frames(), total=src.count, desc=f"import {summary.session_id}", unit="frame", leave=False)
    for index, raw in enumerate(bar):
        summary.read += 1
        name = stamp_name(raw.stamp)
        if name in seen:
            summary.duplicate += 1
            summary.warnings.append(f"{raw.where}: repeats stamp {name}; skipped")
            continue
        seen.add(name)
        if raw.stamp < last:
            summary.out_of_order += 1
        last = max(last, raw.stamp)
        path = work / "frames" / f"{name}.ply"
        if path.is_file():
            summary.already += 1
            frame = read_frame(path, raw.stamp)
        else:
            fields_in = raw.load()
            conv = fields_to_frame(fields_in, raw.stamp, raw.where)
            for note in conv.notes:
                field_notes[note] = field_notes.get(note, 0) + 1
            if conv.frame is None:
                summary.empty += 1
                summary.warnings.append(f"{raw.where}: no point with a return ({conv.n_in} in the cloud); skipped")
                continue
            summary.dropped += conv.n_dropped
            frame = conv.frame
            if src.aside:
                save_npz(aside_path(work, name), **{k: np.asarray(fields_in[k])[conv.keep] for k in src.aside})
            write_frame(path, frame)
            summary.written += 1
        summary.points += len(frame)
        fields |= {k for k in ("time", "ring", "intensity") if getattr(frame, k) is not None}
        names.append(name)
        stamps.append(raw.stamp)
        indices.append(index)
    bar.close()
    summary.warnings += [f"{note} ({n} frames)" for note, n in field_notes.items()]
    return names, stamps, indices, fields


def _write_motion_prior(src: SessionSource, session: Session, stamps: np.ndarray, indices: np.ndarray,
                        summary: ImportSummary) -> None:
    """A session without poses keeps the source's odometry (/tf, else /odom) as odometry.txt, the motion prior of
    the annotation's kiss-icp, where it covers every frame."""
    name = next((k for k in ("tf", "odom") if k in src.odometry), None)
    if name is None:
        return
    odometry = src.odometry[name]
    try:
        session.write_odometry(stamps, odometry.for_frames(stamps, indices, n_source=summary.read))
    except SogmError as e:
        summary.warnings.append(f"the odometry does not cover every frame, so kiss-icp estimates the poses without "
                                f"it ({e})")
        return
    src.meta.setdefault("odometry", {})["motion_prior"] = name
    summary.poses = f"none; odometry.txt from {odometry.describe()} (the annotation's motion prior)"


def import_session(log: Log, src: SessionSource, session_id: str, role: str,
                   poses: PoseSource | None = None) -> ImportSummary:
    """Import `src` as session `session_id` of `log`; see the module docstring."""
    check_session_id(session_id)
    final, staging = log.root / "sessions" / session_id, log.root / ".import" / session_id
    work = _work_folder(log, src, session_id)
    if poses is not None and src.stamps is not None:
        poses.for_frames(src.stamps, np.arange(len(src.stamps)))  # fail before writing any frame

    summary = ImportSummary(session_id, final, src.source, src.format, kept=list(src.aside))
    summary.warnings += src.notes
    names, stamps, indices, fields = _write_frames(src, work, summary)
    if not names:
        example = next((w for w in summary.warnings if "no point with a return" in w), "")
        raise SogmError(f"no usable frames ({summary.read} read, {summary.empty} without a return"
                        + (f"; first: {example}" if example else "") + ")", src.source)
    order = np.argsort(stamps)
    names = [names[i] for i in order]
    stamps_arr, indices_arr = np.asarray(stamps, np.float64)[order], np.asarray(indices)[order]
    summary.fields = ["x", "y", "z"] + [k for k in ("time", "ring", "intensity") if k in fields]

    session = Session(work)
    if poses is not None and getattr(poses, "optional", False):  # odometry chosen by --odometry auto
        try:
            poses.for_frames(stamps_arr, indices_arr, n_source=summary.read)
        except SogmError as e:
            summary.warnings.append(f"the odometry does not cover every frame, so the poses are left to `sogm "
                                    f"annotate` ({e})")
            src.meta.get("odometry", {})["used_as_poses"] = None
            poses = None
    if poses is not None:
        session.write_poses(stamps_arr, poses.for_frames(stamps_arr, indices_arr, n_source=summary.read))
        if gaps := poses.frames_in_gaps(stamps_arr):
            summary.warnings.append(f"{gaps} frames lie between pose stamps more than {POSE_GAP:g} s apart in "
                                    f"{poses.path}: their poses are interpolated across the gap")
        summary.poses = f"{len(stamps_arr)} ({poses.describe()})"
    else:
        _write_motion_prior(src, session, stamps_arr, indices_arr, summary)
    meta = {"role": role, "source": src.source, "format": src.format,
            "sensor": {**_sensor_stats(work, names, stamps_arr), **src.sensor}, "fields": summary.fields,
            "frames": len(names), "stamps": [float(stamps_arr[0]), float(stamps_arr[-1])], **src.meta}
    session.write_meta(meta)
    if work == staging:
        (staging / "import.json").unlink()
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, final)
        try:
            (log.root / ".import").rmdir()
        except OSError:
            pass  # other unfinished imports remain
    return summary
