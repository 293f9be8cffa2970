"""`sogm costmap`: SOGMs -> risk maps -> nav2 costmaps (npz + PNG per SOGM, DIR/costmap_<frame index, 6 digits>).

    sogm costmap RUN LOG --session ID --out DIR [--index I ... | --every N]   predict with a trained run
    sogm costmap --sogm FILE.npz --out DIR              use precomputed SOGMs (key 'sogm': (T,3,H,W) or (N,T,3,H,W);
                                                        optional 'stamps' (N,), 'poses' (N,3) x,y,yaw)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.commands import add_settings_arguments
from sogm.core.errors import SogmError
from sogm.core.settings import settings_from_args
from sogm.costmap.nav2 import Nav2Costmap
from sogm.costmap.risk import RiskConfig, compute_risk
from sogm.data.log import Log
from sogm.inference.predict import Predictor
from sogm.labels.samples import window_frames
from sogm.labels.sogm_labels import source_poses
from sogm.labels.tracks import frame_tracks, session_tracks


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="trained run directory (sogm.inference.predict.Predictor.from_run)")
    p.add_argument("log", nargs="?", type=Path, help="the log holding the session (as `sogm predict`)")
    p.add_argument("--session", help="session id of LOG")
    p.add_argument("--sogm", type=Path, help="npz with precomputed SOGMs instead of RUN LOG --session ID")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--index", type=int, nargs="*", help="frame indices to predict at (default: the last frame)")
    which.add_argument("--every", type=int, metavar="N", help="every N-th frame of the session, from its first")
    p.add_argument("--poses", choices=("log", "annotation", "gt"), default=None,
                   help="poses that merge the frames (default: the session's poses.txt, else the annotation's)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--no-png", action="store_true", help="write only the npz files")
    for name, default in RiskConfig().__dict__.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=default, help=f"RiskConfig.{name}")
    add_settings_arguments(p, "risk map (sogm.costmap.risk.RiskConfig)")


def _yaw_pose(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def _load_sogms(path: Path):
    if not path.exists():
        raise SogmError("no such file", path)
    try:
        with np.load(path) as z:
            if "sogm" not in z:
                raise SogmError(f"npz has no 'sogm' array (keys: {', '.join(z.files) or 'none'})", path)
            sogm = z["sogm"]
            stamps = z["stamps"] if "stamps" in z else None
            poses = z["poses"] if "poses" in z else None
    except (OSError, ValueError) as e:
        raise SogmError(f"cannot read npz: {e}", path) from None
    if sogm.ndim == 4:
        sogm = sogm[None]
    if sogm.ndim != 5:
        raise SogmError(f"'sogm' has shape {sogm.shape}, expected (T,3,H,W) or (N,T,3,H,W)", path)
    n = len(sogm)
    stamps = np.zeros(n) if stamps is None else np.atleast_1d(stamps).astype(float)
    poses = np.zeros((n, 3)) if poses is None else np.asarray(poses, float).reshape(n, 3)
    if len(stamps) != n:
        raise SogmError(f"'stamps' has {len(stamps)} entries for {n} SOGMs", path)
    return ((i, sogm[i], float(stamps[i]), poses[i]) for i in range(n))


def _predict_sogms(run: str, log: Log, session_id: str, indices: list[int] | None, which: str | None = None,
                   every: int | None = None):
    """Checks the run, the session and the indices first (a mistake fails before any work), then -> a generator
    of (sogm, stamp, pose). every: every N-th frame, leaving out those without the run's window of sweeps."""
    session = log.session(session_id)
    session.stamps  # noqa: B018  reads frames/: a session without frames fails here, named
    which = which or ("log" if (session.root / "poses.txt").exists() else "annotation")
    if which == "log":
        poses = session.poses()
        if poses is None:
            raise SogmError("session has no poses.txt (run `sogm annotate` or pass --poses)", session.root)
    else:
        poses = source_poses(log, session.id, which)
    grid = Predictor.run_config(run).grid  # the window the run was trained on
    indices = list(range(0, len(session), every)) if every else indices or [len(session) - 1]
    windows = {}
    for i in indices:
        if not 0 <= i < len(session):
            raise SogmError(f"index {i} must be in 0 .. {len(session) - 1}", session.root)
        try:
            windows[i] = window_frames(session.stamps, i, grid, session.root)  # checked before any prediction
        except SogmError:
            if not every:
                raise
    indices = [i for i in indices if i in windows]
    predictor = Predictor.from_run(run)
    tracks = None
    if grid.track_velocity:  # built (or failing) before any prediction
        tracks = session_tracks(log, session.id, which)

    def predictions():
        for i in indices:
            window = windows[i]  # history sweeps before the session's first frame are None
            frames = [session.read_frame(j) if j >= 0 else None for j in window]
            sogm = predictor.predict_frames(frames, poses[np.maximum(window, 0)],
                                            None if tracks is None else frame_tracks(tracks, i))
            yield i, predictor.for_risk(sogm), float(session.stamps[i]), _yaw_pose(poses[i])
    return predictions()


def run(args: argparse.Namespace) -> int:
    cfg = RiskConfig(**{k: getattr(args, k) for k in RiskConfig().__dict__})
    cfg = settings_from_args(cfg, args.config, args.set)
    if args.every is not None and args.every < 1:
        raise SogmError(f"--every must be >= 1, got {args.every}")
    if args.sogm is not None:
        if args.run or args.log:
            raise SogmError("give either RUN LOG --session ID or --sogm, not both")
        source, what = _load_sogms(args.sogm), str(args.sogm)
    elif args.run and args.log and args.session:
        source = _predict_sogms(args.run, Log(args.log), args.session, args.index, args.poses, args.every)
        what = f"{args.run} on {args.log} session {args.session}"
    else:
        raise SogmError("need RUN LOG --session ID (a trained run and a session of a log) or --sogm FILE.npz")
    written = 0
    for i, sogm, stamp, pose in tqdm(source, desc="costmaps", unit="sogm"):  # i: the frame (or SOGM) index
        maps = compute_risk(sogm, cfg, stamp=stamp, pose=pose)
        cm = Nav2Costmap.from_risk(maps)
        cm.save_npz(args.out / f"costmap_{i:06d}.npz")
        if not args.no_png:
            cm.save_png(args.out / f"costmap_{i:06d}.png")
        written += 1
    print(f"read {what}; wrote {written} costmap(s) (npz{'' if args.no_png else ' + png'}) to {args.out}")
    return 0
