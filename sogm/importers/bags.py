"""ROS 1 bags, ROS 2 bags (sqlite3 or mcap storage) and bare .mcap files with sensor_msgs/PointCloud2.

Read with `rosbags` (no ROS install). The frame stamp is the message header stamp (the bag's
receive time when the header stamp is zero). Bags may hold messages out of stamp order: frames
are named by stamp, so the log is in stamp order anyway; the summary counts how many were out of
order. A message repeating an earlier stamp is skipped with a warning.

Frames (sogm.importers.tf): the clouds' header frame_id is the lidar frame. The bag's /tf_static gives the
lidar's mount on the robot, T_base_lidar (base frame `base_link` unless told), and its /tf (or a nav_msgs/Odometry
topic, /odom by preference) the robot's odometry. The source records both in meta.json (`frame_ids`,
`T_base_lidar`, `odometry`) and offers the odometry as the session's poses (`SessionSource.odometry`), which
`sogm import --odometry` writes as poses.txt (T_odom_lidar = T_odom_base @ T_base_lidar). The points stay in the
lidar frame, as the log format has them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from sogm.core.errors import SogmError
from sogm.data.log import Frame
from sogm.importers.fields import fields_to_frame
from sogm.importers.files import RawFrame, SessionSource
from sogm.importers.pointcloud2 import decode_pointcloud2
from sogm.importers.tf import FrameTree, TransformPoses, matrix_to_translation_quaternion, transform_matrix

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
BASE_FRAME = "base_link"


def cloud_frame(msg, where: str = "PointCloud2") -> Frame | None:
    """A PointCloud2 message (rosbags' or rclpy's) -> a Frame in its header's frame_id at its header's stamp, its
    fields read as the import reads them (sogm.importers.fields); None where no point has a return."""
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return fields_to_frame(decode_pointcloud2(msg, where), stamp, where).frame


def bag_kind(src: Path) -> str | None:
    """'rosbag' | 'ros2' | 'mcap' for a bag path, None when it does not look like one."""
    if src.is_file():
        suffix = src.suffix.lower()
        if suffix == ".bag":
            return "rosbag"
        if suffix == ".mcap":
            return "mcap"
        if suffix == ".db3":
            return "ros2"
        return None
    meta = src / "metadata.yaml"
    if src.is_dir() and meta.is_file():
        text = meta.read_text(errors="replace")
        return "mcap" if re.search(r"storage_identifier:\s*['\"]?mcap", text) else "ros2"
    return None


def _fail(src: Path, what: str, err: BaseException) -> SogmError:
    msg = " ".join(str(err).split()) or type(err).__name__  # one line, as the CLI prints it
    return SogmError(f"cannot read {what}: {msg[:300]}", src)


class _BareMcap:
    """A .mcap file without the metadata.yaml of a ROS 2 bag folder, read with the ROS 2 typestore."""

    def __init__(self, path: Path):
        from rosbags.rosbag2.storage_mcap import McapReader
        from rosbags.typesys import Stores, get_typestore

        self.reader = McapReader(path)
        self.typestore = get_typestore(Stores.LATEST)

    def __enter__(self):
        self.reader.open()
        self.connections = self.reader.connections
        self.topics = {c.topic: c for c in self.connections}
        return self

    def __exit__(self, *exc):
        self.reader.close()
        return False

    def messages(self, connections):
        return self.reader.messages(connections)

    def deserialize(self, raw, msgtype):
        return self.typestore.deserialize_cdr(raw, msgtype)


def _open(src: Path, kind: str):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if kind == "mcap" and src.is_file() and not (src.parent / "metadata.yaml").is_file():
        return _BareMcap(src)
    path = src.parent if src.is_file() and kind in ("ros2", "mcap") else src
    store = get_typestore(Stores.ROS1_NOETIC if kind == "rosbag" else Stores.LATEST)
    return AnyReader([path], default_typestore=store)


def _pointcloud_connections(reader, topic: str | None, src: Path) -> tuple[str, list]:
    by_topic: dict[str, list] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    clouds = sorted(t for t, cs in by_topic.items() if any(c.msgtype == POINTCLOUD2 for c in cs))
    if topic is not None:
        if topic not in by_topic:
            raise SogmError(f"no topic {topic!r} (PointCloud2 topics: {', '.join(clouds) or 'none'})", src)
        if topic not in clouds:
            types = sorted({c.msgtype for c in by_topic[topic]})
            raise SogmError(f"topic {topic!r} is {', '.join(types)}, not {POINTCLOUD2}", src)
        return topic, by_topic[topic]
    if not clouds:
        listing = ", ".join(f"{t} ({by_topic[t][0].msgtype})" for t in sorted(by_topic)) or "none"
        raise SogmError(f"no {POINTCLOUD2} topic (topics: {listing})", src)
    if len(clouds) > 1:  # topics that never got a message do not count
        busy = [t for t in clouds if sum(c.msgcount for c in by_topic[t]) > 0]
        if len(busy) != 1:
            raise SogmError(f"several PointCloud2 topics ({', '.join(busy or clouds)}); choose one with --topic", src)
        clouds = busy
    return clouds[0], by_topic[clouds[0]]


def _stamp(header, t_ns: int) -> float:
    stamp = header.stamp.sec + header.stamp.nanosec * 1e-9
    return stamp if stamp != 0 else t_ns * 1e-9


def _pose_matrix(p) -> np.ndarray:
    return transform_matrix((p.position.x, p.position.y, p.position.z),
                            (p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w))


@dataclass
class BagFrames:
    """What a bag tells of its coordinate frames: the lidar frame (the clouds' frame_id), the transforms of
    /tf_static and /tf (`tf`), and those of /tf_static with a nav_msgs/Odometry topic's poses (`odom`)."""

    lidar: str
    tf: FrameTree = field(default_factory=FrameTree)
    odom: FrameTree = field(default_factory=FrameTree)
    tf_topics: list[str] = field(default_factory=list)
    odom_topic: str | None = None


def _odometry_topic(reader) -> str | None:
    odom = sorted({c.topic for c in reader.connections if c.msgtype == ODOMETRY and c.msgcount > 0})
    return "/odom" if "/odom" in odom else (odom[0] if odom else None)


def read_bag_frames(reader, conns, src: Path) -> BagFrames:
    """Read the lidar's frame_id (first cloud) and every transform and odometry message of an open bag."""
    first = next(iter(reader.messages(conns)), None)
    lidar = _strip_frame(reader.deserialize(first[2], first[0].msgtype).header.frame_id) if first else ""
    out = BagFrames(lidar or "lidar")
    tf_conns = [c for c in reader.connections if c.msgtype.endswith("/TFMessage") or c.msgtype.endswith("tfMessage")]
    out.tf_topics = sorted({c.topic for c in tf_conns if c.msgcount > 0})
    out.odom_topic = _odometry_topic(reader)
    odom_conns = [c for c in reader.connections if c.topic == out.odom_topic and c.msgtype == ODOMETRY]
    if not tf_conns + odom_conns:
        return out  # (messages of no connection would read them all)
    for conn, t_ns, raw in reader.messages(tf_conns + odom_conns):
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype == ODOMETRY:
            out.odom.add(msg.header.frame_id, msg.child_frame_id, _pose_matrix(msg.pose.pose), _stamp(msg.header, t_ns))
            continue
        static = "static" in conn.topic
        for tr in msg.transforms:
            q, v = tr.transform.rotation, tr.transform.translation
            T = transform_matrix((v.x, v.y, v.z), (q.x, q.y, q.z, q.w))
            stamp = None if static else _stamp(tr.header, t_ns)
            out.tf.add(tr.header.frame_id, tr.child_frame_id, T, stamp)
            if static:
                out.odom.add(tr.header.frame_id, tr.child_frame_id, T)
    return out


def _strip_frame(frame: str) -> str:
    return frame.lstrip("/")


def _frames_meta(frames: BagFrames, base: str, src: Path) -> tuple[dict, dict, list[str]]:
    """meta.json's `frame_ids`, `T_base_lidar` and `odometry`, the odometry pose sources by name, and notes."""
    notes, lidar, tree = [], frames.lidar, frames.tf
    mount, mount_from = None, None
    if lidar == base:
        mount, mount_from = np.eye(4), "identity (the clouds are in the base frame)"
    elif base in tree.frames() and lidar in tree.frames() and tree.is_static_path(base, lidar):
        mount, mount_from = tree.lookup(base, lidar, [0.0], static_only=True)[0], "/tf_static"
    else:
        notes.append(f"no static transform {base} -> {lidar} in the bag (/tf_static): the lidar's mount is unknown, "
                     f"and the lidar frame is taken as {base} (sogm import --base-frame names another base frame)")
    sources, odometry = {}, {}
    if mount is not None:
        for name, tree_, topic in (("tf", frames.tf, "/tf"), ("odom", frames.odom, frames.odom_topic)):
            if topic is None or base not in tree_.frames():
                continue
            root = tree_.root(base)
            if root in (base, lidar) or tree_.is_static_path(root, lidar) or tree_.lookup(root, lidar, [0.0]) is None:
                continue
            sources[name] = TransformPoses(tree_, root, base, lidar, topic if name == "odom" else "/tf", src)
            odometry[name] = {"topic": sources[name].topic, "frame": root, "child_frame": base,
                              "messages": int(len(sources[name].stamps))}
    frame_ids = {"lidar": lidar, "base": base if mount is not None else None,
                 "odometry": next((o["frame"] for o in odometry.values()), None)}
    meta = {"frame_ids": frame_ids, "T_base_lidar": None if mount is None else np.round(mount, 9).tolist(),
            "mount_source": mount_from, "odometry": {"available": odometry, "used_as_poses": None}}
    return meta, sources, notes


def bag_source(src: Path, kind: str, topic: str | None = None, base_frame: str = BASE_FRAME) -> SessionSource:
    """A bag's PointCloud2 topic as a session source (opens the bag once to choose the topic and read its frames:
    the lidar's mount on `base_frame` and the odometry, see the module docstring)."""
    src = Path(src)
    try:
        with _open(src, kind) as reader:
            topic, conns = _pointcloud_connections(reader, topic, src)
            count = sum(c.msgcount for c in conns)
            frames = read_bag_frames(reader, conns, src)
    except SogmError:
        raise
    except Exception as e:  # rosbags raises many types on corrupt input
        raise _fail(src, f"{kind} file", e) from None
    meta, odometry, notes = _frames_meta(frames, _strip_frame(base_frame), src)
    name = src.stem if src.is_file() else src.name
    if src.is_file() and kind in ("ros2", "mcap") and (src.parent / "metadata.yaml").is_file():
        name = src.parent.name
    source = f"{src.resolve()}:{topic}"

    def frames() -> Iterator[RawFrame]:
        try:
            with _open(src, kind) as reader:
                _, conns = _pointcloud_connections(reader, topic, src)
                for k, (conn, t_ns, raw) in enumerate(reader.messages(conns)):
                    where = f"{src} message {k} on {topic}"
                    try:
                        msg = reader.deserialize(raw, conn.msgtype)
                    except Exception as e:
                        raise _fail(src, f"message {k} on {topic}", e) from None
                    stamp = _stamp(msg.header, t_ns)
                    yield RawFrame(stamp, where, lambda msg=msg, where=where: decode_pointcloud2(msg, where))
        except SogmError:
            raise
        except Exception as e:
            raise _fail(src, f"{kind} messages", e) from None

    return SessionSource(name, source, kind, count, frames, notes=notes, meta=meta, odometry=odometry)


def _ros_time(store, stamp: float):
    sec = int(np.floor(stamp))
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=min(int(round((stamp - sec) * 1e9)),
                                                                           999_999_999))


def _header(store, kind: str, stamp: float, frame_id: str):
    hdr = dict(stamp=_ros_time(store, stamp), frame_id=frame_id)
    return store.types["std_msgs/msg/Header"](seq=0, **hdr) if kind == "rosbag" else store.types[
        "std_msgs/msg/Header"](**hdr)


def tf_message(store, kind: str, transforms: list[tuple[float, str, str, np.ndarray]]):
    """tf2_msgs/msg/TFMessage of [(stamp, parent, child, T_parent_child)]."""
    T = store.types
    out = []
    for stamp, parent, child, M in transforms:
        v, q = matrix_to_translation_quaternion(np.asarray(M, float))
        transform = T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        out.append(T["geometry_msgs/msg/TransformStamped"](header=_header(store, kind, stamp, parent),
                                                            child_frame_id=child, transform=transform))
    return T[TF_MESSAGE](transforms=out)


def odometry_message(store, kind: str, stamp: float, frame: str, child: str, M: np.ndarray):
    """nav_msgs/msg/Odometry with the pose T_frame_child (zero twist and covariances)."""
    T = store.types
    v, q = matrix_to_translation_quaternion(np.asarray(M, float))
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=v[0], y=v[1], z=v[2]),
                                      orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    zero3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = T["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3)
    return T[ODOMETRY](header=_header(store, kind, stamp, frame), child_frame_id=child,
                       pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                       twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _bag_writer(path: Path, kind: str):
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if kind == "rosbag" else Stores.LATEST)
    if kind == "rosbag":
        return Writer1(path), store, store.serialize_ros1
    if kind in ("ros2", "mcap"):
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        return Writer2(path, version=9, storage_plugin=plugin), store, store.serialize_cdr
    raise SogmError(f"unknown bag kind {kind!r} (rosbag, ros2, mcap)", path)


def write_bag(path: str | Path, kind: str, clouds: list[tuple[float, dict]], topic: str = "/points",
              frame_id: str = "lidar", extra_topics: tuple[str, ...] = (),
              receive_times: list[float] | None = None,
              tf_static: list[tuple[str, str, np.ndarray]] = (),
              tf: list[tuple[float, str, str, np.ndarray]] = (),
              odometry: list[tuple[float, str, str, np.ndarray]] = ()) -> Path:
    """Write clouds [(stamp, encode_pointcloud2(...) attributes)] as a ROS 1 bag ('rosbag'), a ROS 2
    sqlite3 bag ('ros2') or a ROS 2 mcap bag ('mcap') with the rosbags writers. `extra_topics` adds
    empty PointCloud2 topics (for testing topic choice). The bag (receive) time of each message is
    its stamp unless `receive_times` gives them. ROS 2 bags may also hold frames: `tf_static` [(parent, child,
    T_parent_child)] as one /tf_static message, `tf` [(stamp, parent, child, T)] one /tf message each, and
    `odometry` [(stamp, frame, child, T_frame_child)] as nav_msgs/Odometry on /odom. Returns the path."""
    path = Path(path)
    writer, store, serialize = _bag_writer(path, kind)
    T = store.types
    pc2, field_t = T[POINTCLOUD2], T["sensor_msgs/msg/PointField"]
    if kind == "rosbag" and (tf_static or tf or odometry):
        raise SogmError("write_bag writes transforms and odometry into ROS 2 bags only", path)

    def message(stamp: float, a: dict):
        fields = [field_t(name=n, offset=o, datatype=d, count=1) for n, o, d in a["fields"]]
        return pc2(header=_header(store, kind, stamp, frame_id), height=a["height"], width=a["width"], fields=fields,
                   is_bigendian=a["is_bigendian"], point_step=a["point_step"], row_step=a["row_step"],
                   data=a["data"], is_dense=a["is_dense"])

    with writer:
        conn = writer.add_connection(topic, POINTCLOUD2, typestore=store)
        for extra in extra_topics:
            writer.add_connection(extra, POINTCLOUD2, typestore=store)
        messages = []  # (receive time, connection, message, type)
        if tf_static:
            first = min([t for t, _ in clouds] + [t for t, *_ in tf] + [t for t, *_ in odometry])
            messages.append((first, writer.add_connection("/tf_static", TF_MESSAGE, typestore=store),
                             tf_message(store, kind, [(first, *x) for x in tf_static]), TF_MESSAGE))
        if tf:
            c = writer.add_connection("/tf", TF_MESSAGE, typestore=store)
            messages += [(x[0], c, tf_message(store, kind, [x]), TF_MESSAGE) for x in tf]
        if odometry:
            c = writer.add_connection("/odom", ODOMETRY, typestore=store)
            messages += [(x[0], c, odometry_message(store, kind, *x), ODOMETRY) for x in odometry]
        times = [t for t, _ in clouds] if receive_times is None else receive_times
        messages += [(t, conn, (stamp, attrs), POINTCLOUD2) for (stamp, attrs), t in zip(clouds, times, strict=True)]
        for t, c, msg, msgtype in sorted(messages, key=lambda m: m[0]):
            msg = message(*msg) if msgtype == POINTCLOUD2 else msg
            writer.write(c, int(round(t * 1e9)), serialize(msg, msgtype))
    return path
