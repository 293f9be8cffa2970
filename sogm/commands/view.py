"""`sogm view LOG --out FILE.rrd`: a headless rerun recording of a log (and optionally a PNG overview).

With --run RUN the SOGMs of a trained run are added to the same recording by
`sogm.viz.sogm_view.log_run(rec, log, run_dir, session_ids, max_frames)`; with --cost FILE (a learned cost) also the
hand-set and the learned cost of each predicted SOGM, side by side (sogm.viz.cost_view).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sogm.core.errors import SogmError
from sogm.learch.cost import LearnedCost
from sogm.viz.log_view import write_recording
from sogm.viz.overview import overview_png
from sogm.viz.sogm_view import log_run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="log folder (with sessions/)")
    p.add_argument("--out", type=Path, required=True, help="recording to write (.rrd); open with `rerun FILE.rrd`")
    p.add_argument("--session", action="append", help="session id to show (repeatable; default: all)")
    p.add_argument("--max-frames", type=int, help="show at most N evenly spaced frames per session")
    p.add_argument("--png", type=Path, help="also write a top-down PNG overview of the (first or map) session")
    p.add_argument("--run", type=Path, help="a trained run folder: add its predicted and true SOGMs")
    p.add_argument("--cost", type=Path, metavar="FILE",
                   help="with --run: a learned cost (sogm learch train), shown beside the hand-set cost")


def run(args: argparse.Namespace) -> int:
    if args.max_frames is not None and args.max_frames < 1:
        raise SogmError(f"--max-frames must be at least 1, got {args.max_frames}")
    if args.out.suffix != ".rrd":
        raise SogmError("recording file must end in .rrd", args.out)
    if args.run is not None and not args.run.is_dir():
        raise SogmError("run folder not found", args.run)
    if args.cost is not None and args.run is None:
        raise SogmError("--cost shows a learned cost of a run's SOGMs: give --run RUN too")
    cost = LearnedCost.load(args.cost) if args.cost is not None else None  # a bad file fails before any work
    extra = [] if args.run is None else [lambda rec, log: log_run(rec, log, args.run, args.session, args.max_frames,
                                                                  cost)]
    shown = write_recording(args.log, args.out, args.session, args.max_frames, extra=extra)
    print(f"read {args.log}: {len(shown)} session(s)" + (f" and run {args.run}" if args.run else ""))
    for s in shown:
        print(f"  {s['session']}: {s['frames']} frames, {s['points']} points, labels: {', '.join(s['labels'])}, "
              f"poses: {s['poses']}, pedestrians: {'yes' if s['pedestrians'] else 'no'}"
              + (f", {s['disagreements']} annotation/gt disagreements" if s['disagreements'] else ""))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")
    if args.png:
        overview_png(args.log, args.png, session_id=args.session[0] if args.session else None)
        print(f"wrote {args.png}")
    return 0
