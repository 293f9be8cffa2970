"""`sogm predict RUN LOG --session ID --frame I`: one forecast, its latency per stage, optionally saved."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import save_npz
from sogm.data.log import Log
from sogm.inference.predict import Predictor, format_latency, session_poses
from sogm.labels.samples import window_frames
from sogm.labels.tracks import frame_tracks, session_tracks


# ---- command line ------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a run folder written by `sogm train`")
    p.add_argument("log", help="the log holding the frames")
    p.add_argument("--session", required=True, help="session id")
    p.add_argument("--frame", type=int, required=True,
                   help="index of the current frame (the run's earlier input frames are read too: 2 for 0.2 s)")
    p.add_argument("--out", help="write probabilities (41, 3, H, W) float16 and the latency to this .npz")
    p.add_argument("--device", help="cpu, cuda ... (default: cuda when available)")
    p.add_argument("--checkpoint", default="best", choices=("best", "last"))
    p.add_argument("--repeat", type=int, default=1, help="predict this many times and report the median latency")
    p.add_argument("--poses", choices=("annotation", "gt", "log"), default=None,
                   help="which poses merge the frames (default: the run's training source, else the log's poses.txt)")


def run(args) -> int:
    run_dir = Path(args.run)
    log = Log(args.log)
    session = log.session(args.session)
    grid = Predictor.run_config(run_dir).grid  # the window the run was trained on
    n_in = grid.n_input_frames
    if not (0 <= args.frame < len(session)):
        raise SogmError(f"--frame must be in 0 .. {len(session) - 1}", session.root)
    idx = window_frames(session.stamps, args.frame, grid, session.root)  # history before the session: -1 (None)
    which = args.poses
    if which is None:
        info = run_dir / "run.json"
        which = json.loads(info.read_text()).get("source", "annotation") if info.exists() else "annotation"
    tracks = frame_tracks(session_tracks(log, args.session, which), args.frame) if grid.track_velocity else None
    poses = session_poses(log, args.session, which)
    frames = [session.read_frame(i) if i >= 0 else None for i in idx]
    predictor = Predictor.from_run(run_dir, args.device, args.checkpoint)
    print(f"sogm predict: run {run_dir} ({predictor.config.preset}) on {predictor.device}; "
          f"session {args.session} frames {idx[-n_in]}..{idx[-1]}"
          + (f", history {', '.join(str(i) for i in idx[:-n_in])}" if len(idx) > n_in else "")
          + f" (poses: {which})", file=sys.stderr)
    runs = []
    for _ in range(max(1, args.repeat)):
        probs = predictor.predict_frames(frames, poses[np.maximum(idx, 0)], tracks)
        runs.append(predictor.last_latency)
    latency = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    print(f"latency{' (median of %d)' % len(runs) if len(runs) > 1 else ''}: {format_latency(latency)}")
    dyn = probs[:, -1]
    print(f"dynamic occupancy: max p {dyn.max().item():.3f}, cells with p > 0.5 at 1/2/3/4 s: "
          + "/".join(str(int((dyn[s] > 0.5).sum())) for s in (10, 20, 30, 40) if s < len(dyn)))
    if args.out:
        save_npz(args.out, probs=probs.cpu().numpy().astype(np.float16),
                 latency_ms=json.dumps(latency), session=args.session, frame=args.frame,
                 stamp=float(session.stamps[args.frame]), dl=predictor.config.grid.dl, dt=predictor.config.grid.dt)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0

