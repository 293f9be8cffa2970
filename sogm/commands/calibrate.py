"""`sogm calibrate RUN [LOG...]`: fit the run's forecast to the risk maps' scale on its validation sessions."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sogm.core.io import write_json
from sogm.data.log import Log
from sogm.evaluation.calibrate import fit_calibration
from sogm.inference.calibration import CALIBRATION_FILE, SMOOTHING


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a trained run folder")
    p.add_argument("logs", nargs="*", type=Path, metavar="LOG", help="default: the run's training logs")
    p.add_argument("--sessions", nargs="*", default=None, help="default: the run's validation sessions")
    p.add_argument("--checkpoint", default="best", choices=("best", "last"))
    p.add_argument("--beta", type=float, default=1.0, help="F-beta whose best threshold is anchored (>1: recall)")
    p.add_argument("--anchor", type=float, default=0.5, help="calibrated probability of that threshold")
    p.add_argument("--smooth-steps", type=int, default=5, help="window over horizon steps")
    p.add_argument("--smooth", default="median", choices=SMOOTHING,
                   help="median: running median of the steps' thresholds; "
                        "pooled: best F of the window's pooled histograms")
    p.add_argument("--min-precision", type=float, default=0.0,
                   help="raise thresholds whose cells are less than this share occupied on validation")
    p.add_argument("--target", choices=("annotation", "gt"), default=None,
                   help="labels the forecast is fitted to (default: those that chose the run's checkpoint, its "
                        "training labels; gt, simulator truth, is a research option)")
    p.add_argument("--device", default=None)


def run(args: argparse.Namespace) -> int:
    cal, info = fit_calibration(args.run, args.logs or None, args.sessions, checkpoint=args.checkpoint,
                                beta=args.beta, anchor=args.anchor, smooth_steps=args.smooth_steps,
                                smooth=args.smooth, min_precision=args.min_precision, target=args.target,
                                device=args.device)
    path = Path(args.run) / CALIBRATION_FILE
    write_json(path, {**cal.to_dict(), "fitted_on": info})
    dyn, recall = cal.thresholds[:, -1], np.array(info["recall"], float)[:, -1]
    precision = np.array(info["precision"], float)[:, -1]
    steps = [k for k in (0, 5, 10, 20, 40) if k < len(dyn)]
    shown = ", ".join(f"{k * 0.1:.1f} s {dyn[k]:.2f}" for k in steps)
    covered = ", ".join(f"{k * 0.1:.1f} s {recall[k]:.2f} / {precision[k]:.2f}" for k in steps)
    names = ", ".join(Log.short_name(s) for s in info["sessions"])
    print(f"calibrate: {info['n_frames']} frames of {names} ({info['target']} labels); dynamic thresholds {shown} "
          f"-> {cal.anchor}; written to {path}")
    print(f"calibrate: at the thresholds, recall / precision of the true future dynamic cells: {covered}")
    return 0

