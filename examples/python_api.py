#!/usr/bin/env python3
"""The Python API in a few lines: load a trained run, predict on a log's frames, turn the SOGMs into costmaps.

    python examples/python_api.py RUN LOG [--session ID] [--frames 5] [--out DIR]

After `sogm run BAG --out OUT`: RUN is OUT/train and LOG is OUT/log. Writes DIR/costmap_<i>.npz and .png, and
DIR/costmaps_mcap/ (OccupancyGrid messages), and prints what it did.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sogm.costmap.frames import costmap_in_base, session_mount
from sogm.costmap.live import Latencies, replay_session, session_live
from sogm.costmap.ros_export import write_costmap_mcap
from sogm.data.annotation import annotation_poses
from sogm.data.log import Log
from sogm.inference.predict import Predictor
from sogm.labels.samples import window_frames


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("log", type=Path)
    p.add_argument("--session", help="default: the log's last session")
    p.add_argument("--frames", type=int, default=5, help="costmaps at this many evenly spaced frames")
    p.add_argument("--out", type=Path, default=Path("api_costmaps"))
    args = p.parse_args()

    predictor = Predictor.from_run(args.run)  # best.pt (its weight average), with the run's calibration
    grid = predictor.config.grid  # the SOGM grid and the window of sweeps the run was trained on
    log = Log(args.log)
    session = log.session(args.session or log.session_ids()[-1])
    poses = annotation_poses(log, session.id)  # T_world_lidar per frame (sogm annotate)
    mount, frame_id = session_mount(session.meta)  # T_base_lidar from the bag's /tf_static (identity without)

    # 1. one frame by hand: its window of sweeps -> SOGM (41, 3, H, W) -> risk -> nav2 costmaps in base_link
    i = len(session) - 1
    window = window_frames(session.stamps, i, grid, session.root)  # sweep indices, oldest first
    frames = [session.read_frame(j) if j >= 0 else None for j in window]
    sogm = predictor.for_risk(predictor.predict_frames(frames, poses[np.maximum(window, 0)]))
    cm = costmap_in_base(sogm, poses[i], mount, float(session.stamps[i]), frame_id=frame_id, grid=grid)
    cm.save_npz(args.out / f"costmap_{i:06d}.npz")
    cm.save_png(args.out / f"costmap_{i:06d}.png")
    print(f"frame {i}: SOGM {sogm.shape}, costmap {cm.static_cost.shape} in {cm.frame_id}, origin {cm.origin}, "
          f"{int((cm.dynamic_cost[10] == 254).sum())} lethal cells 1 s ahead; {predictor.last_latency}")

    # 2. the whole session, one sweep at a time, as the ROS 2 node sees it (sogm.costmap.live), into an MCAP
    live, lat = session_live(predictor, session), Latencies()
    every = max(1, len(session) // args.frames)
    counts = write_costmap_mcap(args.out / "costmaps_mcap", (c for _, c in replay_session(live, session, poses,
                                                                                        every, lat)))
    print(f"{lat.summary()['costmaps']} costmaps, {lat.summary()['total_ms']} ms per sweep; MCAP topics {counts}")


if __name__ == "__main__":
    main()
