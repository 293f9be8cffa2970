"""The annotation layout inside a log, and its readers (the API later stages code against).

annotation/
    map/map.npz                  permanent map voxels, the mapping session's ground model (written last)
    map/meta.json                what built it: sessions, config, counts
    <session-id>/poses.txt       T_world_sensor at every frame stamp, TUM (given or estimated + aligned)
    <session-id>/poses.json      where the poses came from (given / kiss-icp), alignment fitness
    <session-id>/frames.json     the frames annotated (Session.fingerprint) and the sweeps skipped as unreadable;
                                 a session whose frames no longer match it is annotated again
    <session-id>/trace.npz       cached occupancy statistics of the session (internal)
    <session-id>/labels/<stamp>.npy   uint8 per point, index-aligned with the frame (sogm.core.classes.Label)
    <session-id>/report.json     counts per class, timings, warnings; written last: the session is finished
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.data.log import Log, Session, stamp_name
from sogm.data.poses import read_tum


def as_log(log_or_path) -> Log:
    return log_or_path if isinstance(log_or_path, Log) else Log(log_or_path)


def session_dir(log: Log, session_id: str) -> Path:
    return log.annotation_dir / session_id


def map_dir(log: Log) -> Path:
    return log.annotation_dir / "map"


def labels_path(log: Log, session_id: str, stamp: float) -> Path:
    return session_dir(log, session_id) / "labels" / f"{stamp_name(stamp)}.npy"


def frames_path(log: Log, session_id: str) -> Path:
    return session_dir(log, session_id) / "frames.json"


def poses_path(log: Log, session_id: str) -> Path:
    return session_dir(log, session_id) / "poses.txt"


def report_path(log: Log, session_id: str) -> Path:
    return session_dir(log, session_id) / "report.json"


def is_annotated(log, session_id: str) -> bool:
    """True when the session's annotation is finished (its report.json exists)."""
    return report_path(as_log(log), session_id).exists()


def read_report(log, session_id: str) -> dict:
    p = report_path(as_log(log), session_id)
    if not p.exists():
        raise SogmError("session is not annotated (no report.json); run `sogm annotate`", p)
    return json.loads(p.read_text())


def annotation_labels(log, session_id: str, i: int, session: Session | None = None) -> np.ndarray:
    """(N_i,) uint8 labels of the i-th frame (stamp order) of a session, index-aligned with its points.
    `session`: the session's Session, when the caller holds one (its frame list is not read again)."""
    log = as_log(log)
    session = session if session is not None else log.session(session_id)
    if not is_annotated(log, session_id):
        raise SogmError("session is not annotated (no report.json); run `sogm annotate`",
                        report_path(log, session_id))
    if not 0 <= i < len(session):
        raise SogmError(f"frame index {i} out of range (session has {len(session)} frames)", session.root)
    p = labels_path(log, session_id, float(session.stamps[i]))
    if not p.exists():
        raise SogmError("labels missing for this frame (rerun `sogm annotate --force`)", p)
    return np.load(p)


def annotation_poses(log, session_id: str) -> np.ndarray:
    """(N, 4, 4) T_world_sensor used by the annotation, one per frame (stamp order), shared world frame."""
    log = as_log(log)
    session = log.session(session_id)
    p = poses_path(log, session_id)
    stamps, poses = read_tum(p)
    if len(stamps) != len(session) or np.abs(stamps - session.stamps).max() > 1e-4:
        raise SogmError(f"annotation poses do not match the session's {len(session)} frames (its frames changed "
                        "since it was annotated: rerun `sogm annotate`)", p)
    return poses
