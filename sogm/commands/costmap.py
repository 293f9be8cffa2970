"""`sogm costmap`: SOGMs -> risk maps -> nav2 costmaps (npz + PNG per SOGM, DIR/costmap_<frame index, 6 digits>).

With a run, the costmaps are in the session's levelled base frame: its meta.json's mount T_base_lidar (a bag's
/tf_static; the identity for logs without one, whose lidar is the robot frame) is applied where the lidar-centred
SOGM becomes costmaps (sogm.costmap.frames). `--mcap DIR` also writes the layers as OccupancyGrid messages.
`--cost learned.json` also writes a learned cost's maps beside each (DIR/costmap_<index>_learned.npz + .png;
sogm.learch.costmap describes them).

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
from sogm.costmap.frames import costmap_in_base, session_mount, sogm_in_base
from sogm.costmap.nav2 import Nav2Costmap
from sogm.costmap.risk import RiskConfig, compute_risk
from sogm.costmap.ros_export import HORIZONS, write_costmap_mcap
from sogm.data.log import Log
from sogm.inference.predict import Predictor
from sogm.labels.samples import window_frames
from sogm.labels.sogm_labels import source_poses
from sogm.labels.tracks import frame_tracks, session_tracks
from sogm.learch.cost import LearnedCost
from sogm.learch.costmap import LearnedCostmap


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
    p.add_argument("--cost", type=Path, metavar="FILE",
                   help="a learned cost (sogm learch train): also write its cost maps beside the hand-set ones "
                        "(costmap_<index>_learned.npz and .png, sogm.learch.costmap)")
    p.add_argument("--mcap", type=Path, metavar="DIR",
                   help="also write the layers as nav_msgs/OccupancyGrid messages: a ROS 2 bag (MCAP) folder")
    p.add_argument("--horizons", type=float, nargs="+", default=list(HORIZONS),
                   help="with --mcap: the dynamic layers written, s ahead (default 0 1 2 3 4)")
    for name, default in RiskConfig().__dict__.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=float, default=default, help=f"RiskConfig.{name}")
    add_settings_arguments(p, "risk map (sogm.costmap.risk.RiskConfig)")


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
            yield i, predictor.for_risk(sogm), float(session.stamps[i]), poses[i]
    return predictions()


def run(args: argparse.Namespace) -> int:
    cfg = RiskConfig(**{k: getattr(args, k) for k in RiskConfig().__dict__})
    cfg = settings_from_args(cfg, args.config, args.set)
    if args.every is not None and args.every < 1:
        raise SogmError(f"--every must be >= 1, got {args.every}")
    cost = LearnedCost.load(args.cost) if args.cost is not None else None  # a bad file fails before any work
    if args.sogm is not None:
        if args.run or args.log:
            raise SogmError("give either RUN LOG --session ID or --sogm, not both")
        source, what = _load_sogms(args.sogm), str(args.sogm)
        to_costmap = lambda sogm, stamp, pose: Nav2Costmap.from_risk(compute_risk(sogm, cfg, stamp=stamp,  # noqa: E731
                                                                                  pose=pose))
        in_base = lambda sogm, pose: (sogm, None)  # noqa: E731  the costmap grid is the SOGM's
    elif args.run and args.log and args.session:
        log = Log(args.log)
        source = _predict_sogms(args.run, log, args.session, args.index, args.poses, args.every)
        what = f"{args.run} on {args.log} session {args.session}"
        mount, frame_id = session_mount(log.session(args.session).meta)  # the lidar on the robot (identity: none)
        to_costmap = lambda sogm, stamp, pose: costmap_in_base(sogm, pose, mount, stamp, cfg, frame_id)  # noqa: E731
        in_base = lambda sogm, pose: sogm_in_base(sogm, pose, mount)[:2]  # noqa: E731  the costmap grid's cells
    else:
        raise SogmError("need RUN LOG --session ID (a trained run and a session of a log) or --sogm FILE.npz")
    written = []

    def costmaps():
        for i, sogm, stamp, pose in tqdm(source, desc="costmaps", unit="sogm"):  # i: the frame (or SOGM) index
            cm = to_costmap(sogm, stamp, pose)
            cm.save_npz(args.out / f"costmap_{i:06d}.npz")
            if not args.no_png:
                cm.save_png(args.out / f"costmap_{i:06d}.png")
            if cost is not None:
                base, unknown = in_base(sogm, pose)
                learned = LearnedCostmap.from_sogm(cost, base, cm, unknown, str(args.cost))
                learned.save_npz(args.out / f"costmap_{i:06d}_learned.npz")
                if not args.no_png:
                    learned.save_png(args.out / f"costmap_{i:06d}_learned.png")
            written.append(cm.frame_id)
            yield cm

    if args.mcap is not None:
        write_costmap_mcap(args.mcap, costmaps(), args.horizons)
    else:
        for _ in costmaps():
            pass
    frame = f" in frame {written[0]}" if written else ""
    print(f"read {what}; wrote {len(written)} costmap(s) (npz{'' if args.no_png else ' + png'}){frame} to {args.out}"
          + (f", each with the learned cost of {args.cost} beside it (_learned)" if cost is not None else "")
          + (f", and their OccupancyGrid layers to {args.mcap}" if args.mcap is not None else ""))
    return 0
