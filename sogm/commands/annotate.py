"""`sogm annotate LOG`: label every point of a log (sogm.annotate), settings from --config / --set."""

from __future__ import annotations

import argparse

from sogm.annotate.config import AnnotateConfig
from sogm.annotate.pipeline import annotate_log
from sogm.commands import add_settings_arguments
from sogm.core.settings import settings_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="log root (the folder holding sessions/)")
    parser.add_argument("--workers", type=int, default=1, help="sessions annotated in parallel processes")
    parser.add_argument("--session", default=None, help="annotate only this session (builds the map if needed)")
    parser.add_argument("--force", action="store_true",
                        help="delete annotation/ and rebuild everything (with --session: that session's labels)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_settings_arguments(parser, "annotation (sogm.annotate.config.AnnotateConfig)")


def run(args: argparse.Namespace) -> int:
    config = settings_from_args(AnnotateConfig(), args.config, args.set)
    reports = annotate_log(args.log, workers=max(1, args.workers), session=args.session,
                           progress=not args.quiet, force=args.force, config=config)
    for sid, r in reports.items():
        shares = " ".join(f"{k} {100 * v:.1f}%" for k, v in r["shares"].items())
        print(f"{sid}: {r['frames']} frames, {r['points']} points: {shares}  ({r['frames_per_s']:.1f} frames/s)")
        for w in r["warnings"]:
            print(f"  warning: {w}")
    return 0
