"""Sessions whose frames changed since they were annotated (frames added, removed or changed): annotated again.

annotation/<sid>/frames.json, written with the poses (stage 1), holds the fingerprint of the frames that the
annotation was made from (sogm.data.log.Session.fingerprint); a rerun compares it with the session's frames now.
"""

from __future__ import annotations

import json
import logging
import os
import shutil

import numpy as np

from sogm.annotate.report import skipped_record
from sogm.core.errors import SogmError
from sogm.data import annotation as out
from sogm.data.log import Log, Session
from sogm.data.poses import read_tum

logger = logging.getLogger(__name__)


def frames_record(session: Session) -> dict:
    """What annotation/<sid>/frames.json holds: the frames annotated and the sweeps skipped as unreadable."""
    return {"frames": len(session), "fingerprint": session.fingerprint(), "skipped": skipped_record(session)}


def frames_changed(log: Log, sid: str) -> bool:
    """Whether the session's annotation was made from other frames than the session holds now (frames added,
    removed or changed; a bad sweep removed is no change). Annotations from before frames.json: their poses must
    be for the frames' stamps."""
    if not out.session_dir(log, sid).is_dir():
        return False
    session = log.session(sid)
    path = out.frames_path(log, sid)
    if path.exists():
        try:
            return json.loads(path.read_text())["fingerprint"] != session.fingerprint()
        except (OSError, ValueError, KeyError, TypeError):
            return True
    if not out.poses_path(log, sid).exists():
        return False  # nothing that depends on the frames yet: stage 1 writes it
    try:
        stamps, _ = read_tum(out.poses_path(log, sid))
    except SogmError:
        return True
    return len(stamps) != len(session) or bool(np.abs(stamps - session.stamps).max() > 1e-4)


def _discard(path) -> None:
    """Remove a folder at once (renamed aside first): a run killed meanwhile finds it whole or gone."""
    if path.exists():
        aside = path.with_name(f".discard-{path.name}-{os.getpid()}")
        os.replace(path, aside)
        shutil.rmtree(aside)


def redo_changed_sessions(log: Log) -> list[str]:
    """Sessions whose frames changed since they were annotated are annotated again, not refused: their annotation
    goes, the map goes (it holds their statistics), and every session is labelled again on the new map. When the
    mapping session changed, everything is redone (the runs are aligned to its poses). -> the changed sessions."""
    for p in log.annotation_dir.glob(".discard-*") if log.annotation_dir.is_dir() else []:
        shutil.rmtree(p, ignore_errors=True)  # left by a run killed while discarding
    sids = log.session_ids()
    changed = [s for s in sids if frames_changed(log, s)]
    if not changed:
        return []
    map_sid = log.map_session().id
    logger.warning(f"annotate: the frames of session(s) {', '.join(changed)} changed since they were annotated: "
                   f"{'everything' if map_sid in changed else 'those sessions and the map'} is annotated again")
    _discard(out.map_dir(log))  # first: every session's labels read it
    for s in sids:
        out.report_path(log, s).unlink(missing_ok=True)
    for s in sids if map_sid in changed else changed:
        _discard(out.session_dir(log, s))
    return changed
