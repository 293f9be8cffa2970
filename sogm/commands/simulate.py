"""`sogm simulate`: record a simulated multi-session log with ground truth."""

from __future__ import annotations

import argparse

from sogm.simulator.crowd import CROWDS
from sogm.simulator.layouts import LAYOUTS
from sogm.simulator.lidar import PRESETS
from sogm.simulator.overview import overview_png
from sogm.simulator.simulate import simulate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="log directory to write (sessions/<id>/...)")
    parser.add_argument("--sessions", type=int, default=3, help="sessions: the first maps, the others are runs")
    parser.add_argument("--frames", type=int, default=100, help="lidar sweeps per session (10 Hz)")
    parser.add_argument("--seed", type=int, default=0, help="world and everything in it; same seed, same files")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="vlp32", help="lidar model")
    parser.add_argument("--crowd", type=str.upper, choices=[c for c in CROWDS], default="MEDIUM",
                        help="pedestrian density in run sessions")
    parser.add_argument("--layout", choices=LAYOUTS, default=None, help="layout family (default: chosen by seed)")
    parser.add_argument("--inattentive", type=float, default=0.0,
                        help="share of people who do not avoid the robot (sogm nav uses 0.25)")
    parser.add_argument("--with-poses", action="store_true",
                        help="also write poses.txt (true poses) for pipelines that are given poses")
    parser.add_argument("--no-gt", action="store_true",
                        help="leave no simulator truth (no gt/ folders): a log as a user's robot records it")
    parser.add_argument("--overview", type=str, default=None, metavar="PNG",
                        help="also draw a top-down overview of every session (world, paths, labelled sweeps)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    log = simulate(args.out, sessions=args.sessions, frames=args.frames, seed=args.seed, preset=args.preset,
                   crowd=args.crowd, progress=not args.quiet, with_poses=args.with_poses, layout=args.layout,
                   inattentive=args.inattentive, gt=not args.no_gt)
    for s in log.sessions():
        m = s.meta
        print(f"{s.id}: {len(s)} frames, {m.get('people', '?')} people, layout {m.get('layout', '?')}")
    print(f"wrote {log.root}")
    if args.overview:
        print(f"wrote {overview_png(log, args.overview)}")
    return 0
