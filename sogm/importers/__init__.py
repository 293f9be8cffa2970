"""Convert lidar recordings into the log layout of sogm.data.log.

Formats (`--format auto` picks by what SRC is):
    folder   a folder of .ply / .pcd / KITTI .bin frames (stamps from times.txt or the file names)
    npy      a folder of organised range images: .npy (or one-array .npz) files (rows, cols, C); --fields names
             the channels, rows become rings, extra channels (labels) are kept in import/<stamp>.npz
    utin3d   runs/<date>/velodyne_frames/<stamp>.ply; every run becomes a session named <date>
    rosbag   a ROS 1 .bag file
    ros2     a ROS 2 bag folder (metadata.yaml + .db3)
    mcap     a ROS 2 bag folder with mcap storage, or a bare .mcap file
Bags import one sensor_msgs/PointCloud2 topic (--topic; default the only one). Several SRC folders (folder
and npy formats) become one session, their frames in stamp order (train/ and val/ of one drive).

Bags also give the lidar's mount on the robot (/tf_static: T_base_lidar, recorded in meta.json) and the robot's
odometry (/tf, or nav_msgs/Odometry): `odometry` ("auto", "tf" or "odom"; "none" by default) writes it, composed
with the mount, as the session's poses.txt (T_odom_lidar), as `--poses FILE` would (sogm.importers.tf).

Roles: a session is "map" when the log has no map session yet (the first of several UTIn3D runs),
else "run"; --role forces one role. Points without a return (NaN/inf, at the origin, or range 0) are dropped and
counted.
"""

from __future__ import annotations

from pathlib import Path

from sogm.core.errors import SogmError
from sogm.data.log import ROLES, Log, Session
from sogm.importers.arrays import ARRAY_SUFFIXES, array_source, parse_fields
from sogm.importers.bags import BASE_FRAME, bag_kind, bag_source
from sogm.importers.files import FRAME_SUFFIXES, SessionSource, folder_source, source_name, utin3d_sources
from sogm.importers.poses_in import PoseSource
from sogm.importers.session_writer import ImportSummary, check_session_id, import_session, safe_id

FORMATS = ("auto", "folder", "npy", "utin3d", "rosbag", "ros2", "mcap")
ODOMETRY = ("none", "auto", "tf", "odom")  # where a bag session's poses.txt comes from (none: sogm annotate)
MULTI_FOLDER_FORMATS = ("folder", "npy")

__all__ = ["FORMATS", "ODOMETRY", "ImportSummary", "detect_format", "import_log"]


def detect_format(src: Path) -> str:
    """The format of SRC, or SogmError saying what SRC looked like."""
    if not src.exists():
        raise SogmError("source not found", src)
    kind = bag_kind(src)
    if kind:
        return kind
    if src.is_dir():
        if (src / "velodyne_frames").is_dir() or (src / "runs").is_dir() or any(
                (p / "velodyne_frames").is_dir() for p in src.iterdir() if p.is_dir()):
            return "utin3d"
        suffixes = {p.suffix.lower() for p in src.iterdir() if not p.name.startswith(".")}
        if suffixes & set(FRAME_SUFFIXES) or (src / "velodyne").is_dir():
            return "folder"
        if suffixes & set(ARRAY_SUFFIXES):
            return "npy"
        raise SogmError(f"unknown format: folder has no frame files ({', '.join(FRAME_SUFFIXES + ARRAY_SUFFIXES)}), "
                        "no runs/, and no metadata.yaml", src)
    raise SogmError(f"unknown format {src.suffix!r} (expected a folder, .bag, .mcap or a ROS 2 bag folder)", src)


def _sources(srcs: list[Path], fmt: str, topic: str | None, rate: float,
             fields: tuple[str, ...] | None, base_frame: str = BASE_FRAME) -> list[SessionSource]:
    src = srcs[0]
    if topic is not None and fmt in ("folder", "npy", "utin3d"):
        raise SogmError(f"--topic applies to bags, not to the {fmt} format", src)
    if fields is not None and fmt != "npy":
        raise SogmError(f"--fields names the channels of range images (.npy/.npz), not of the {fmt} format", src)
    if len(srcs) > 1 and fmt not in MULTI_FOLDER_FORMATS:
        raise SogmError(f"several sources make one session only for the {' and '.join(MULTI_FOLDER_FORMATS)} "
                        f"formats, not {fmt}: import them one at a time", src)
    if fmt in MULTI_FOLDER_FORMATS:
        bad = next((s for s in srcs if not s.is_dir()), None)
        if bad is not None:
            raise SogmError(f"--format {fmt} needs a folder", bad)
        return [folder_source(srcs, rate) if fmt == "folder" else array_source(srcs, fields, rate)]
    if fmt == "utin3d":
        if not src.is_dir():
            raise SogmError("--format utin3d needs a folder", src)
        return utin3d_sources(src)
    if fmt in ("rosbag", "ros2", "mcap"):
        found = bag_kind(src)
        if found is None or (found != fmt and {found, fmt} != {"ros2", "mcap"}):
            raise SogmError(f"not a {fmt} bag" + (f" (looks like {found})" if found else ""), src)
        return [bag_source(src, fmt, topic, base_frame)]
    raise SogmError(f"unknown format {fmt!r} (choose from {', '.join(FORMATS)})", src)


def _format_of(srcs: list[Path], fmt: str) -> str:
    for s in srcs:
        if not s.exists():
            raise SogmError("source not found", s)
    if fmt != "auto":
        return fmt
    found = [detect_format(s) for s in srcs]
    if len(set(found)) > 1:
        raise SogmError(f"the sources are of different formats ({', '.join(sorted(set(found)))})", srcs[0].parent)
    return found[0]


def _kitti_poses_in_lidar_frame(pose_source: PoseSource, srcs: list[Path], source: SessionSource) -> None:
    if len(srcs) > 1:
        raise SogmError("KITTI poses are one row per frame of one folder; give TUM poses (matched by stamp) "
                        "for several folders", pose_source.path)
    src = srcs[0]
    seq = src.parent if src.name == "velodyne" else src  # sequences/NN/{velodyne/, calib.txt}
    if (seq / "calib.txt").is_file():
        pose_source.in_lidar_frame(seq / "calib.txt")
    else:
        source.notes.append(f"KITTI poses taken as the lidar's own (no calib.txt in {seq}; KITTI "
                            "odometry's poses/NN.txt are the camera's and need its Tr)")


def _odometry_poses(source: SessionSource, choice: str, where: Path):
    """The bag's odometry as the session's poses (sogm.importers.tf.TransformPoses), or None."""
    if choice not in ODOMETRY:
        raise SogmError(f"odometry must be one of {', '.join(ODOMETRY)}, got {choice!r}")
    if choice == "none":
        return None
    have = source.odometry
    name = next((k for k in ("tf", "odom") if k in have), None) if choice == "auto" else choice
    if name is None:
        return None
    if name not in have:
        what = ", ".join(f"{k} ({v.topic}: {v.root} -> {v.base})" for k, v in have.items()) or "none"
        raise SogmError(f"no {name} odometry of the base frame in the source (odometry found: {what}; the mount "
                        f"base -> lidar must be in /tf_static)", where)
    poses = have[name]
    poses.optional = choice == "auto"  # auto: where it does not cover every frame, the annotation estimates them
    source.meta["odometry"]["used_as_poses"] = name
    return poses


def import_log(src: str | Path | list, out: str | Path, fmt: str = "auto", topic: str | None = None,
               poses: str | Path | None = None, session_id: str | None = None, role: str | None = None,
               rate: float = 10.0, fields: str | tuple[str, ...] | None = None, odometry: str = "none",
               base_frame: str = BASE_FRAME) -> list[ImportSummary]:
    """Import SRC (a path, or several folders that make one session) into the log at OUT (created if needed);
    returns one summary per session. `fields`: the channel names of range images ("x,y,z,intensity,range,label").
    Bags: `base_frame` is the robot frame the lidar's mount is read against, and `odometry` ("auto", "tf",
    "odom") writes the bag's odometry as poses.txt ("auto": where it has some and it covers every frame)."""
    srcs = [Path(src)] if isinstance(src, (str, Path)) else [Path(s) for s in src]
    out = Path(out)
    if not srcs:
        raise SogmError("no source given")
    if role is not None and role not in ROLES:
        raise SogmError(f"role must be one of {ROLES}, got {role!r}")
    fields = parse_fields(fields) if isinstance(fields, str) else fields
    fmt = _format_of(srcs, fmt)
    if odometry not in ODOMETRY:
        raise SogmError(f"odometry must be one of {', '.join(ODOMETRY)}, got {odometry!r}")
    if odometry != "none" and fmt not in ("rosbag", "ros2", "mcap"):
        raise SogmError(f"--odometry reads a bag's /tf or /odom, not the {fmt} format", srcs[0])
    if odometry != "none" and poses is not None:
        raise SogmError("give the poses either as --poses FILE or from the bag's --odometry, not both", srcs[0])
    sources = _sources(srcs, fmt, topic, rate, fields, base_frame)
    if len(srcs) > 1:
        sources[0].name = source_name(srcs)
    if session_id is not None:
        check_session_id(session_id)
        if len(sources) > 1:
            raise SogmError(f"--session-id names one session but SRC holds {len(sources)} runs", srcs[0])
    if poses is not None and len(sources) > 1:
        raise SogmError(f"--poses is for one session but SRC holds {len(sources)} runs", srcs[0])
    pose_source = PoseSource(poses) if poses is not None else _odometry_poses(sources[0], odometry, srcs[0])
    if pose_source is not None and pose_source.kind == "kitti" and fmt == "folder":
        _kitti_poses_in_lidar_frame(pose_source, srcs, sources[0])
    if out.exists() and not out.is_dir():
        raise SogmError("output exists and is not a folder", out)
    if out.exists() and not (out / "sessions").is_dir() and any(out.iterdir()):
        raise SogmError("output folder exists and is not a sogm log (no sessions/)", out)
    log = Log(out, create=True)

    ids = [session_id or safe_id(s.name) for s in sources]
    if len(set(ids)) != len(ids):
        raise SogmError("runs give repeated session ids", srcs[0])
    existing = {}
    for sid in log.session_ids():
        if (log.root / "sessions" / sid / "meta.json").is_file():
            existing[sid] = Session(log.root / "sessions" / sid).meta["role"]
    have_map = "map" in existing.values()
    summaries = []
    for sid, s in zip(ids, sources):
        r = role or existing.get(sid) or ("run" if have_map else "map")
        have_map |= r == "map"
        summaries.append(import_session(log, s, sid, r, pose_source))
    return summaries
