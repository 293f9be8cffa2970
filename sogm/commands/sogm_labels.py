"""`sogm sogm-labels LOG...`: build and cache the SOGM targets of annotated (or simulated) logs."""

from __future__ import annotations

import argparse
from pathlib import Path

from sogm.data.log import Log
from sogm.labels.sogm_labels import SOURCES, build_sogm_labels


# ---- command line ----------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="log root(s)")
    parser.add_argument("--source", choices=SOURCES, default="annotation",
                        help="labels from `sogm annotate` (default) or from simulator truth (gt/)")
    parser.add_argument("--sessions", nargs="*", default=None, help="only these session ids (default: all)")
    parser.add_argument("--force", action="store_true", help="rebuild even if cached")


def run(args: argparse.Namespace) -> int:
    for root in args.logs:
        log = Log(root)
        sids = args.sessions if args.sessions else log.session_ids()
        for sid in sids:  # a session of mostly bad sweeps (or none) fails here, before any work
            log.session(sid).stamps
        for sid in sids:
            out = build_sogm_labels(log, sid, source=args.source, force=args.force)
            session = log.session(sid)
            skipped = session.skipped
            note = f" ({len(skipped)} sweeps skipped, empty or unreadable)" if skipped else ""
            print(f"sogm-labels: {log.root} session {sid} ({args.source}): {len(session)} frames{note} -> {out}")
    return 0
