"""ROS 1 bags, ROS 2 bags (sqlite3 or mcap storage) and bare .mcap files with sensor_msgs/PointCloud2.

Read with `rosbags` (no ROS install). The frame stamp is the message header stamp (the bag's
receive time when the header stamp is zero). Bags may hold messages out of stamp order: frames
are named by stamp, so the log is in stamp order anyway; the summary counts how many were out of
order. A message repeating an earlier stamp is skipped with a warning.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from sogm.core.errors import SogmError
from sogm.importers.files import RawFrame, SessionSource
from sogm.importers.pointcloud2 import decode_pointcloud2

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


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


def bag_source(src: Path, kind: str, topic: str | None = None) -> SessionSource:
    """A bag's PointCloud2 topic as a session source (opens the bag once to choose the topic)."""
    src = Path(src)
    try:
        with _open(src, kind) as reader:
            topic, conns = _pointcloud_connections(reader, topic, src)
            count = sum(c.msgcount for c in conns)
    except SogmError:
        raise
    except Exception as e:  # rosbags raises many types on corrupt input
        raise _fail(src, f"{kind} file", e) from None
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
                    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                    if stamp == 0:
                        stamp = t_ns * 1e-9
                    yield RawFrame(stamp, where, lambda msg=msg, where=where: decode_pointcloud2(msg, where))
        except SogmError:
            raise
        except Exception as e:
            raise _fail(src, f"{kind} messages", e) from None

    return SessionSource(name, source, kind, count, frames)


def write_bag(path: str | Path, kind: str, clouds: list[tuple[float, dict]], topic: str = "/points",
              frame_id: str = "lidar", extra_topics: tuple[str, ...] = (),
              receive_times: list[float] | None = None) -> Path:
    """Write clouds [(stamp, encode_pointcloud2(...) attributes)] as a ROS 1 bag ('rosbag'), a ROS 2
    sqlite3 bag ('ros2') or a ROS 2 mcap bag ('mcap') with the rosbags writers. `extra_topics` adds
    empty PointCloud2 topics (for testing topic choice). The bag (receive) time of each message is
    its stamp unless `receive_times` gives them. Returns the path."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    store = get_typestore(Stores.ROS1_NOETIC if kind == "rosbag" else Stores.LATEST)
    T = store.types
    pc2, field_t, header_t, time_t = (T[POINTCLOUD2], T["sensor_msgs/msg/PointField"], T["std_msgs/msg/Header"],
                                      T["builtin_interfaces/msg/Time"])

    def message(stamp: float, a: dict):
        sec = int(np.floor(stamp))
        nsec = min(int(round((stamp - sec) * 1e9)), 999_999_999)
        hdr = dict(stamp=time_t(sec=sec, nanosec=nsec), frame_id=frame_id)
        header = header_t(seq=0, **hdr) if kind == "rosbag" else header_t(**hdr)
        fields = [field_t(name=n, offset=o, datatype=d, count=1) for n, o, d in a["fields"]]
        return pc2(header=header, height=a["height"], width=a["width"], fields=fields,
                   is_bigendian=a["is_bigendian"], point_step=a["point_step"], row_step=a["row_step"],
                   data=a["data"], is_dense=a["is_dense"])

    if kind == "rosbag":
        writer = Writer1(path)
        serialize = store.serialize_ros1
    elif kind in ("ros2", "mcap"):
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = store.serialize_cdr
    else:
        raise SogmError(f"unknown bag kind {kind!r} (rosbag, ros2, mcap)", path)
    with writer:
        conn = writer.add_connection(topic, POINTCLOUD2, typestore=store)
        for extra in extra_topics:
            writer.add_connection(extra, POINTCLOUD2, typestore=store)
        times = [t for t, _ in clouds] if receive_times is None else receive_times
        for (stamp, attrs), t in zip(clouds, times, strict=True):
            writer.write(conn, int(round(t * 1e9)), serialize(message(stamp, attrs), POINTCLOUD2))
    return path
