"""`sogm import` from ROS 1 bags, ROS 2 bags and MCAP (written with the rosbags writers), and PointCloud2 decoding."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.data.log import Log
from sogm.importers import detect_format, import_log
from sogm.importers.bags import write_bag
from sogm.importers.pointcloud2 import decode_pointcloud2, encode_pointcloud2


def velodyne_cloud(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"x": rng.uniform(-20, 20, n).astype(np.float32), "y": rng.uniform(-20, 20, n).astype(np.float32),
            "z": rng.uniform(-1, 3, n).astype(np.float32), "intensity": rng.uniform(0, 255, n).astype(np.float32),
            "ring": rng.integers(0, 32, n).astype(np.uint16),
            "time": np.sort(rng.uniform(-0.1, 0, n)).astype(np.float32)}


STAMPS = [1700000000.0, 1700000000.1, 1700000000.2]


@pytest.mark.parametrize("kind", ["rosbag", "ros2", "mcap"])
def test_bag_round_trip(tmp_path, kind):
    clouds = [velodyne_cloud(200, k) for k in range(3)]
    name = "drive.bag" if kind == "rosbag" else "drive"
    bag = write_bag(tmp_path / name, kind, [(t, encode_pointcloud2(c)) for t, c in zip(STAMPS, clouds)],
                    topic="/velodyne_points")
    assert detect_format(bag) == kind
    (summary,) = import_log(bag, tmp_path / "log")
    assert summary.written == 3 and summary.fields == ["x", "y", "z", "time", "ring", "intensity"]
    s = Log(tmp_path / "log").session("drive")
    assert s.meta["format"] == kind and s.meta["source"].endswith(":/velodyne_points")
    np.testing.assert_allclose(s.stamps, STAMPS)
    for k, c in enumerate(clouds):
        f = s.read_frame(k)
        np.testing.assert_array_equal(f.points, np.column_stack([c["x"], c["y"], c["z"]]))
        np.testing.assert_array_equal(f.ring, c["ring"])
        np.testing.assert_array_equal(f.intensity, c["intensity"])
        np.testing.assert_allclose(f.time, c["time"], atol=1e-7)


def test_bare_mcap_file_and_file_inside_bag_folder(tmp_path):
    clouds = [velodyne_cloud(50, k) for k in range(2)]
    bag = write_bag(tmp_path / "m", "mcap", [(t, encode_pointcloud2(c)) for t, c in zip(STAMPS, clouds)])
    inner = next(bag.glob("*.mcap"))
    bare = tmp_path / "solo.mcap"
    shutil.copy(inner, bare)  # no metadata.yaml beside it
    assert detect_format(bare) == "mcap"
    assert main(["import", str(bare), str(tmp_path / "log")]) == 0
    assert main(["import", str(inner), str(tmp_path / "log"), "--format", "mcap"]) == 0
    log = Log(tmp_path / "log")
    assert log.session_ids() == ["m", "solo"]
    for sid in ("m", "solo"):
        np.testing.assert_array_equal(log.session(sid).read_frame(1).points[:, 0], clouds[1]["x"])
    assert log.session("m").role == "run"  # the log already had its map session


def test_organised_cloud_with_nan_padding_big_endian_and_ns_times(tmp_path):
    h, w = 4, 8
    rng = np.random.default_rng(3)
    fields = {"x": rng.normal(size=h * w), "y": rng.normal(size=h * w), "z": rng.normal(size=h * w),
              "t": (np.arange(h * w) * 1000).astype(np.uint32),
              "reflectivity": rng.integers(0, 255, h * w).astype(np.uint16),
              "channel": np.repeat(np.arange(h), w).astype(np.uint8)}
    fields["x"][[0, 5, 9]] = np.nan  # no return
    bag = write_bag(tmp_path / "os.bag", "rosbag",
                    [(5.0, encode_pointcloud2(fields, height=h, is_bigendian=True, row_padding=6))])
    (summary,) = import_log(bag, tmp_path / "log")
    assert summary.dropped == 3 and summary.points == h * w - 3
    f = Log(tmp_path / "log").session("os").read_frame(0)
    keep = np.isfinite(fields["x"])
    np.testing.assert_allclose(f.points[:, 1], fields["y"][keep], rtol=1e-6)
    np.testing.assert_allclose(f.time, fields["t"][keep] * 1e-9, rtol=1e-6)
    np.testing.assert_array_equal(f.ring, fields["channel"][keep])
    np.testing.assert_array_equal(f.intensity, fields["reflectivity"][keep])


def test_decode_handles_gaps_between_fields_and_repeated_names():
    rec = np.zeros(3, dtype={"names": ["x", "y", "z", "i"], "formats": ["<f4", "<f4", "<f4", "<f8"],
                             "offsets": [0, 4, 8, 16], "itemsize": 32})
    rec["x"], rec["i"] = [1, 2, 3], [0.5, 1.5, 2.5]
    F = lambda n, o, d: SimpleNamespace(name=n, offset=o, datatype=d, count=1)  # noqa: E731
    msg = SimpleNamespace(height=1, width=3, point_step=32, row_step=96, is_bigendian=False,
                          data=np.frombuffer(rec.tobytes(), np.uint8),
                          fields=[F("x", 0, 7), F("y", 4, 7), F("z", 8, 7), F("i", 16, 8), F("x", 24, 7)])
    d = decode_pointcloud2(msg, "msg")
    np.testing.assert_array_equal(d["x"], [1, 2, 3])
    np.testing.assert_array_equal(d["i"], [0.5, 1.5, 2.5])
    msg.fields = msg.fields[:3] + [F("i", 28, 8)]
    with pytest.raises(SogmError, match="exceeds point_step"):
        decode_pointcloud2(msg, "msg")
    msg.fields = [F("x", 0, 9)]
    with pytest.raises(SogmError, match="unknown datatype 9"):
        decode_pointcloud2(msg, "msg")
    msg.fields, msg.data = [F("x", 0, 7)], msg.data[:50]
    with pytest.raises(SogmError, match="50 bytes, expected 96"):
        decode_pointcloud2(msg, "msg")


def test_out_of_order_empty_and_all_nan_messages(tmp_path):
    xyz_only = lambda k: {a: velodyne_cloud(30, k)[a] for a in "xyz"}  # noqa: E731
    nan = xyz_only(7)
    nan["z"][:] = np.nan
    msgs = [(1.2, encode_pointcloud2(xyz_only(0))), (1.0, encode_pointcloud2(xyz_only(1))),
            (1.1, encode_pointcloud2(nan)), (1.3, encode_pointcloud2({a: np.zeros(0, np.float32) for a in "xyz"})),
            (1.4, encode_pointcloud2(xyz_only(2)))]
    bag = write_bag(tmp_path / "b", "ros2", msgs)
    (summary,) = import_log(bag, tmp_path / "log")
    assert (summary.read, summary.written, summary.empty) == (5, 3, 2)
    s = Log(tmp_path / "log").session("b")
    np.testing.assert_allclose(s.stamps, [1.0, 1.2, 1.4])
    assert s.read_frame(0).time is None and s.read_frame(0).ring is None
    assert any("message" in w and "no point with a return" in w for w in summary.warnings)


def test_out_of_order_header_stamps_are_sorted(tmp_path):
    """Bag time in order, header stamps not (a lagging driver): frames are stored in stamp order, and counted."""
    clouds = [velodyne_cloud(20, k) for k in range(3)]
    bag = write_bag(tmp_path / "o.bag", "rosbag", [(t, encode_pointcloud2(c)) for t, c in zip([3.0, 2.9, 3.2], clouds)],
                    receive_times=[3.05, 3.1, 3.25])
    (summary,) = import_log(bag, tmp_path / "log")
    assert summary.out_of_order == 1
    s = Log(tmp_path / "log").session("o")
    np.testing.assert_allclose(s.stamps, [2.9, 3.0, 3.2])
    np.testing.assert_array_equal(s.read_frame(0).points[:, 0], clouds[1]["x"])


def test_topic_choice(tmp_path):
    c = encode_pointcloud2(velodyne_cloud(10, 0))
    bag = write_bag(tmp_path / "t.bag", "rosbag", [(1.0, c)], topic="/front", extra_topics=("/rear",))
    (summary,) = import_log(bag, tmp_path / "a")  # /rear has no messages: /front is the only real one
    assert summary.source.endswith(":/front")
    with pytest.raises(SogmError, match=r"no topic '/nope' \(PointCloud2 topics: /front, /rear\)"):
        import_log(bag, tmp_path / "b", topic="/nope")
    (summary,) = import_log(bag, tmp_path / "c", topic="/front", session_id="front")
    assert summary.written == 1


def test_several_busy_topics_need_a_choice(tmp_path, capsys):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.LATEST)
    T = store.types
    a = encode_pointcloud2(velodyne_cloud(10, 0))
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="l"),
        height=1, width=a["width"], is_bigendian=False, point_step=a["point_step"], row_step=a["row_step"],
        fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in a["fields"]],
        data=a["data"], is_dense=True)
    with Writer(tmp_path / "two", version=9) as w:
        for topic in ("/a", "/b"):
            conn = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=store)
            w.write(conn, 1_000_000_000, store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
        s = w.add_connection("/status", "std_msgs/msg/String", typestore=store)
        w.write(s, 1_000_000_000, store.serialize_cdr(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    assert main(["import", str(tmp_path / "two"), str(tmp_path / "log")]) == 2
    assert "several PointCloud2 topics (/a, /b); choose one with --topic" in capsys.readouterr().err
    assert main(["import", str(tmp_path / "two"), str(tmp_path / "log"), "--topic", "/status"]) == 2
    assert "is std_msgs/msg/String" in capsys.readouterr().err
    assert main(["import", str(tmp_path / "two"), str(tmp_path / "log"), "--topic", "/b"]) == 0


# ---- frames: the lidar's mount (/tf_static) and the robot's odometry (/tf, /odom) ------------------------------
def pose(x, y, z, yaw=0.0, roll=0.0):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [roll, 0.0, yaw]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


MOUNT = pose(0.3, 0.0, 0.5, yaw=np.pi / 2, roll=0.02)
CLOUD_STAMPS = [10.0, 10.1, 10.2, 10.3]


def odometry_at(t: float) -> np.ndarray:
    """T_odom_base: driving along x at 1 m/s, turning at 0.5 rad/s."""
    return pose(t - 10.0, 0.2 * (t - 10.0), 0.0, yaw=0.5 * (t - 10.0))


def framed_bag(tmp_path, name="framed", static=True, tf=True, odom=False, odom_stamps=None, **kw):
    clouds = [(t, encode_pointcloud2(velodyne_cloud(40, k))) for k, t in enumerate(CLOUD_STAMPS)]
    stamps = odom_stamps if odom_stamps is not None else np.arange(9.95, 10.36, 0.05)
    return write_bag(tmp_path / name, "mcap", clouds, frame_id="velodyne",
                     tf_static=[("base_link", "velodyne", MOUNT)] if static else [],
                     tf=[(t, "odom", "base_link", odometry_at(t)) for t in stamps] if tf else [],
                     odometry=[(t, "odom", "base_link", odometry_at(t)) for t in stamps] if odom else [], **kw)


def test_the_mount_and_tf_odometry_are_recorded_and_give_the_poses(tmp_path):
    bag = framed_bag(tmp_path)
    (summary,) = import_log(bag, tmp_path / "plain")  # default: recorded, not used as poses
    s = Log(tmp_path / "plain").session("framed")
    assert s.poses() is None and s.meta["odometry"]["used_as_poses"] is None
    # kept as the annotation's motion prior instead: T_odom_lidar at every frame
    assert s.meta["odometry"]["motion_prior"] == "tf" and "motion prior" in summary.poses
    np.testing.assert_allclose(s.odometry(), np.stack([odometry_at(t) @ MOUNT for t in CLOUD_STAMPS]), atol=1e-6)
    assert s.meta["frame_ids"] == {"lidar": "velodyne", "base": "base_link", "odometry": "odom"}
    np.testing.assert_allclose(s.meta["T_base_lidar"], MOUNT, atol=1e-8)
    assert s.meta["odometry"]["available"]["tf"] == {"topic": "/tf", "frame": "odom", "child_frame": "base_link",
                                                     "messages": 9}
    (summary,) = import_log(bag, tmp_path / "posed", odometry="tf")
    s = Log(tmp_path / "posed").session("framed")
    assert "odometry odom -> base_link from /tf" in summary.poses and s.meta["odometry"]["used_as_poses"] == "tf"
    want = np.stack([odometry_at(t) @ MOUNT for t in CLOUD_STAMPS])  # T_odom_lidar; the points stay in the lidar's
    np.testing.assert_allclose(s.poses(), want, atol=1e-6)
    np.testing.assert_array_equal(s.read_frame(0).points[:, 0], velodyne_cloud(40, 0)["x"])


def test_odometry_messages_on_odom_and_a_localised_root(tmp_path):
    bag = framed_bag(tmp_path, "od", tf=False, odom=True)
    (summary,) = import_log(bag, tmp_path / "log", odometry="auto")  # no /tf: auto takes /odom
    s = Log(tmp_path / "log").session("od")
    assert s.meta["odometry"]["used_as_poses"] == "odom" and s.meta["odometry"]["available"]["odom"]["topic"] == "/odom"
    np.testing.assert_allclose(s.poses()[2], odometry_at(10.2) @ MOUNT, atol=1e-6)
    # a localisation's map -> odom on /tf: the poses are in the root of the tree, `map`
    clouds = [(t, encode_pointcloud2(velodyne_cloud(40, k))) for k, t in enumerate(CLOUD_STAMPS)]
    shift = pose(5.0, -2.0, 0.0, yaw=0.3)
    tf = [(t, "odom", "base_link", odometry_at(t)) for t in np.arange(9.95, 10.36, 0.05)]
    tf += [(t, "map", "odom", shift) for t in (9.9, 10.5)]
    bag = write_bag(tmp_path / "loc", "ros2", clouds, frame_id="velodyne", tf_static=[("base_link", "velodyne", MOUNT)],
                    tf=tf)
    import_log(bag, tmp_path / "log2", odometry="tf")
    s = Log(tmp_path / "log2").session("loc")
    assert s.meta["frame_ids"]["odometry"] == "map"
    np.testing.assert_allclose(s.poses()[1], shift @ odometry_at(10.1) @ MOUNT, atol=1e-6)


def test_without_a_mount_or_odometry_it_says_so(tmp_path, capsys):
    bag = framed_bag(tmp_path, "bare", static=False)
    (summary,) = import_log(bag, tmp_path / "log")
    s = Log(tmp_path / "log").session("bare")
    assert s.meta["T_base_lidar"] is None and s.meta["frame_ids"]["base"] is None
    assert any("no static transform base_link -> velodyne" in w for w in summary.warnings)
    with pytest.raises(SogmError, match="no tf odometry of the base frame"):
        import_log(bag, tmp_path / "log2", odometry="tf")
    (summary,) = import_log(bag, tmp_path / "log3", odometry="auto")  # nothing to use: annotation estimates them
    assert Log(tmp_path / "log3").session("bare").poses() is None
    # another base frame name, and the CLI
    other = framed_bag(tmp_path, "foot", tf=False)
    assert main(["import", str(other), str(tmp_path / "log4"), "--base-frame", "velodyne"]) == 0
    np.testing.assert_allclose(Log(tmp_path / "log4").session("foot").meta["T_base_lidar"], np.eye(4))
    capsys.readouterr()
    from sogm.data.log import Frame, write_frame

    folder = tmp_path / "frames"
    write_frame(folder / "1.000000.ply", Frame(1.0, np.ones((5, 3), np.float32)))
    assert main(["import", str(folder), str(tmp_path / "log5"), "--odometry", "tf"]) == 2
    assert "--odometry" in capsys.readouterr().err


def test_odometry_that_misses_frames_is_left_to_the_annotation_under_auto(tmp_path):
    bag = framed_bag(tmp_path, "late", odom_stamps=np.arange(10.15, 10.36, 0.05))  # starts after the first sweeps
    (summary,) = import_log(bag, tmp_path / "log", odometry="auto")
    s = Log(tmp_path / "log").session("late")
    assert s.poses() is None and s.meta["odometry"]["used_as_poses"] is None and s.odometry() is None
    assert any("does not cover every frame" in w for w in summary.warnings)
    with pytest.raises(SogmError, match="outside the odometry's stamps"):
        import_log(bag, tmp_path / "log2", odometry="tf")


def test_frame_tree_lookups():
    from sogm.importers.tf import FrameTree

    tree = FrameTree()
    tree.add("base_link", "velodyne", MOUNT)
    tree.add("base_link", "imu", pose(0, 0, 0.1))
    for t in (0.0, 1.0):
        tree.add("odom", "base_link", pose(t, 0, 0, yaw=t), stamp=t)
    np.testing.assert_allclose(tree.lookup("velodyne", "imu", [0.0])[0], np.linalg.inv(MOUNT) @ pose(0, 0, 0.1))
    mid = tree.lookup("odom", "velodyne", [0.5])[0]  # interpolated: linear translation, slerp rotation
    np.testing.assert_allclose(mid, pose(0.5, 0, 0, yaw=0.5) @ MOUNT, atol=1e-9)
    assert tree.root("velodyne") == "odom" and tree.lookup("odom", "nowhere", [0.0]) is None
    assert tree.is_static_path("base_link", "velodyne") and not tree.is_static_path("odom", "velodyne")
