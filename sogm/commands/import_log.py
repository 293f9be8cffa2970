"""`sogm import SRC [SRC ...] LOG`: convert a folder of frames or of range-image arrays (.npy), a UTIn3D root, a
ROS 1/2 bag or an MCAP file into a log; several folders of one recording become one session."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sogm.core.errors import SogmError
from sogm.data.log import ROLES
from sogm.importers import FORMATS, ODOMETRY, import_log
from sogm.importers.bags import BASE_FRAME


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("src", type=Path, nargs="+",
                   help="folder of frames (.ply/.pcd/.bin) or range images (.npy/.npz), UTIn3D root, .bag, ROS 2 "
                        "bag folder or .mcap; several folders (train/ val/) become one session, in stamp order")
    p.add_argument("out", type=Path, help="log folder to create or add sessions to")
    p.add_argument("--format", default="auto", choices=FORMATS, help="source format (default: detect)")
    p.add_argument("--topic", help="PointCloud2 topic of a bag (default: the only one)")
    p.add_argument("--poses", type=Path, help="TUM (t x y z qx qy qz qw) or KITTI (3x4 rows) T_world_sensor")
    p.add_argument("--odometry", default="none", choices=ODOMETRY,
                   help="bags: write the robot's odometry (/tf, or nav_msgs/Odometry on /odom), composed with the "
                        "lidar's mount from /tf_static, as the session's poses.txt (auto: /tf, else /odom, where "
                        "the bag has them and they cover every frame; default none: sogm annotate estimates them, "
                        "with the odometry, where there is one, as kiss-icp's motion prior: odometry.txt)")
    p.add_argument("--base-frame", default=BASE_FRAME,
                   help="bags: the robot frame the lidar's mount (/tf_static) is read against (default base_link)")
    p.add_argument("--session-id", help="session id (default: the source's name; UTIn3D: each run's date)")
    p.add_argument("--role", choices=ROLES, help="session role (default: map if the log has none, else run)")
    p.add_argument("--rate", type=float, default=10.0,
                   help="frame rate for frames named by number without times.txt (default 10 Hz)")
    p.add_argument("--fields", metavar="NAMES",
                   help="range images: the channels' names, comma-separated, '_' to skip one (default by channel "
                        "count: 6 = x,y,z,intensity,range,label; 5 = x,y,z,intensity,range; 4 = x,y,z,intensity; "
                        "3 = x,y,z); channels that are no point field are kept in import/<stamp>.npz")


def run(args: argparse.Namespace) -> int:
    if args.rate <= 0:
        raise SogmError(f"--rate must be positive, got {args.rate}")
    summaries = import_log(args.src, args.out, args.format, args.topic, args.poses, args.session_id,
                           args.role, args.rate, args.fields, args.odometry, args.base_frame)
    for s in summaries:
        lines = s.lines()
        shown = [ln for ln in lines if not ln.startswith("warning:")]
        warn = [ln for ln in lines if ln.startswith("warning:")]
        print(f"session {s.session_id}:")
        for ln in shown:
            print("  " + ln)
        for ln in warn[:10]:
            print(f"  {ln}", file=sys.stderr)
        if len(warn) > 10:
            print(f"  ... and {len(warn) - 10} more warnings", file=sys.stderr)
    return 0
