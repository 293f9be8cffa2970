"""`sogm nav-view TRACE.npz --out FILE.rrd`: replay a navigation episode's trace in rerun (headless).

Traces are written by `sogm nav ... --trace` (OUT/<predictor>/<seed>_<crowd>.trace.npz); open the recording with
`rerun FILE.rrd`. The recording itself is sogm.viz.nav_view.write_recording.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sogm.viz.nav_view import load_trace, write_recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("trace", type=Path, help="an episode trace (.trace.npz from `sogm nav --trace`)")
    p.add_argument("--out", type=Path, required=True, help="output .rrd")


def run(args: argparse.Namespace) -> int:
    path = write_recording(load_trace(args.trace), args.out)
    print(f"read {args.trace}; wrote {path}")
    return 0
