"""`sogm simulate`: record a simulated multi-session log with ground truth."""

from __future__ import annotations

import argparse

from sogm.simulator.crowd import BEHAVIOURS, CROWDS
from sogm.simulator.layouts import LAYOUTS
from sogm.simulator.lidar import PRESETS
from sogm.simulator.overview import overview_png
from sogm.simulator.simulate import FIELDS, simulate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="log directory to write (sessions/<id>/...)")
    parser.add_argument("--sessions", type=int, default=3, help="sessions: the first maps, the others are runs")
    parser.add_argument("--frames", type=int, default=100, help="lidar sweeps per session")
    parser.add_argument("--seed", type=int, default=0, help="world and everything in it; same seed, same files")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="vlp32", help="lidar model")
    parser.add_argument("--crowd", type=str.upper, choices=[c for c in CROWDS], default="MEDIUM",
                        help="pedestrian density in run sessions")
    parser.add_argument("--crowd-behaviour", choices=BEHAVIOURS, default="random",
                        help="random: people walk between random points of each session; intent: the building's "
                             "routines (places of interest, queues, groups), the same in every session of a seed")
    parser.add_argument("--layout", choices=LAYOUTS, default=None, help="layout family (default: chosen by seed)")
    parser.add_argument("--inattentive", type=float, default=0.0,
                        help="share of people who do not avoid the robot (sogm nav uses 0.25)")
    parser.add_argument("--with-poses", action="store_true",
                        help="also write poses.txt (true poses) for pipelines that are given poses")
    parser.add_argument("--no-gt", action="store_true",
                        help="leave no simulator truth (no gt/ folders): a log as a user's robot records it")
    real = parser.add_argument_group("conditions of real recordings (the sweeps are rendered the same, then changed "
                                     "as a driver or an upstream filter would)")
    real.add_argument("--fields", choices=FIELDS, default="all",
                      help="point fields written: all (x y z time ring intensity), xyzi or xyz (no time: each sweep "
                           "deskewed to its stamp)")
    real.add_argument("--no-ground", action="store_true", help="ground returns removed upstream")
    real.add_argument("--crop", type=float, default=None, metavar="M", help="returns beyond this range removed")
    real.add_argument("--fixed", action="store_true", help="the sensor never moves (a tripod at the robot's start)")
    real.add_argument("--park", action="store_true", help="the robot stands still for the middle half of a session")
    real.add_argument("--rate", type=float, default=None, metavar="HZ",
                      help="the lidar spinning at another rate (columns per turn scale with the period)")
    parser.add_argument("--overview", type=str, default=None, metavar="PNG",
                        help="also draw a top-down overview of every session (world, paths, labelled sweeps)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    log = simulate(args.out, sessions=args.sessions, frames=args.frames, seed=args.seed, preset=args.preset,
                   crowd=args.crowd, progress=not args.quiet, with_poses=args.with_poses, layout=args.layout,
                   inattentive=args.inattentive, gt=not args.no_gt, fields=args.fields, ground=not args.no_ground,
                   crop=args.crop, fixed=args.fixed, park=args.park, rate_hz=args.rate,
                   crowd_behaviour=args.crowd_behaviour)
    for s in log.sessions():
        m = s.meta
        print(f"{s.id}: {len(s)} frames, {m.get('people', '?')} people, layout {m.get('layout', '?')}")
    print(f"wrote {log.root}")
    if args.overview:
        print(f"wrote {overview_png(log, args.overview)}")
    return 0
