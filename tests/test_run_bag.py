"""`sogm run` on a user's ROS 2 bag: frames from /tf_static and /tf, a nav2 map and OccupancyGrid MCAP that
independent readers load, and the ROS 2 node's code path (sogm.costmap.live) replaying the bag.

The bag is a short simulated session (people walking) written as PointCloud2 in a lidar frame `velodyne` that
is mounted on `base_link` with a yaw and an offset (/tf_static), with the robot's odometry odom -> base_link on
/tf. The training is tiny (a few steps of a small network): the test checks the plumbing, not the forecast.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sogm.cli import main
from sogm.costmap.nav2 import Nav2Costmap
from sogm.data.log import Log
from sogm.importers.bags import write_bag
from sogm.importers.pointcloud2 import encode_pointcloud2
from sogm.inference.predict import Predictor

TINY = {"preset": "small", "backbone": {"first_features": 8, "num_layers": 2},
        "net2d": {"channels": [8, 8, 8], "prop_channels": 8},
        "train": {"batch_size": 1, "steps_per_epoch": 2, "epochs": 1, "val_batches": 2}}
FRAMES = 14
EVERY = 4


def mount() -> np.ndarray:
    """T_base_lidar: the lidar 0.25 m forward, 0.1 m right, 0.45 m up, turned 0.5 rad to the left."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.5).as_matrix()
    T[:3, 3] = [0.25, -0.1, 0.45]
    return T


def nav2_table(v: np.ndarray) -> np.ndarray:
    """nav2_costmap_2d's cost -> OccupancyGrid translation, written out independently of the package."""
    v = np.asarray(v, np.int64)
    out = np.where(v == 0, 0, 1 + (97 * (v - 1)) // 251)
    return np.select([v == 253, v == 254, v == 255], [99, 100, -1], out).astype(np.int8)


def bag_from_session(session, path):
    M = mount()
    clouds, tf = [], []
    for i, T_world_lidar in enumerate(session.gt_poses()):
        f = session.read_frame(i)
        clouds.append((f.stamp, encode_pointcloud2({"x": f.points[:, 0], "y": f.points[:, 1], "z": f.points[:, 2],
                                                     "intensity": f.intensity, "ring": f.ring, "time": f.time})))
        tf.append((f.stamp, "odom", "base_link", T_world_lidar @ np.linalg.inv(M)))
        if i + 1 < len(session):  # odometry faster than the lidar, as a robot publishes it
            tf.append((f.stamp + 0.05, "odom", "base_link",
                       0.5 * (T_world_lidar + session.gt_poses()[i + 1]) @ np.linalg.inv(M)))
    tf = [(t, p, c, _orthonormal(T)) for t, p, c, T in tf]
    return write_bag(path, "mcap", clouds, topic="/points", frame_id="velodyne",
                     tf_static=[("base_link", "velodyne", M)], tf=tf)


def _orthonormal(T):
    out = T.copy()
    u, _, vt = np.linalg.svd(T[:3, :3])
    out[:3, :3] = u @ vt
    return out


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    from sogm.simulator import simulate

    root = tmp_path_factory.mktemp("run_bag")
    sim = simulate(root / "sim", sessions=2, frames=FRAMES, seed=1, preset="vlp32", crowd="HIGH", progress=False)
    session = sim.session("s01_run")
    bag = bag_from_session(session, root / "hallway")
    (root / "tiny.json").write_text(json.dumps(TINY))
    out = root / "out"
    argv = ["run", str(bag), "--topic", "/points", "--out", str(out), "--config", str(root / "tiny.json"),
            "--max-steps", "2", "--every", str(EVERY), "--view-frames", "2", "--processes", "1", "--workers", "1"]
    with pytest.MonkeyPatch.context() as mp:
        # TorchScript tracing (the CPU predictor's latency optimisation, tested in test_predict.py) costs tens of
        # seconds per input shape on a busy 2-core machine, more than the few predictions here take: run eager
        mp.setattr(Predictor, "_traced", lambda self, method, inputs: getattr(self.model, method))
        assert main(argv) == 0
    return {"out": out, "bag": bag, "session": session, "argv": argv}


def test_the_mount_and_odometry_are_read_and_recorded(ran):
    s = Log(ran["out"] / "log").session("hallway")
    assert s.meta["frame_ids"] == {"lidar": "velodyne", "base": "base_link", "odometry": "odom"}
    np.testing.assert_allclose(s.meta["T_base_lidar"], mount(), atol=1e-8)
    assert s.meta["mount_source"] == "/tf_static" and s.meta["odometry"]["used_as_poses"] == "tf"
    # poses.txt is T_odom_lidar = T_odom_base @ T_base_lidar: the lidar's true poses; the points stay in its frame
    np.testing.assert_allclose(s.poses(), ran["session"].gt_poses(), atol=1e-5)
    np.testing.assert_array_equal(s.read_frame(3).points, ran["session"].read_frame(3).points)


def test_the_nav2_map_loads_as_map_server_reads_it(ran):
    folder = ran["out"] / "map"
    meta = yaml.safe_load((folder / "map.yaml").read_text())
    assert meta["mode"] == "trinary" and meta["negate"] == 0 and meta["resolution"] == pytest.approx(0.1)
    assert len(meta["origin"]) == 3 and meta["origin"][2] == 0
    img = np.asarray(Image.open(folder / meta["image"]))
    assert img.dtype == np.uint8 and set(np.unique(img)) <= {0, 205, 254}
    occ = (255 - img.astype(float)) / 255  # map_server, negate 0
    cls = np.where(occ > meta["occupied_thresh"], 100, np.where(occ < meta["free_thresh"], 0, -1))
    assert (cls == 100).sum() > 50 and (cls == 0).sum() > 500 and (cls == -1).sum() > 0
    h, res, (x0, y0, _) = img.shape[0], meta["resolution"], meta["origin"]

    def pixel(xy):  # world x, y -> (row, col) of the image: origin is the lower-left pixel's corner
        col = np.floor((xy[:, 0] - x0) / res).astype(int)
        return h - 1 - np.floor((xy[:, 1] - y0) / res).astype(int), col

    # the robot drove on free floor (its true path, in the odometry frame = the annotation's world here)
    r, c = pixel(ran["session"].gt_poses()[:, :2, 3])
    assert (cls[r, c] == 100).sum() == 0 and (cls[r, c] == 0).mean() > 0.7
    # occupied pixels are the simulated world's walls and furniture: near points the lidar hit above the floor
    s = ran["session"]
    hits = np.concatenate([s.read_frame(i).points @ T[:3, :3].T + T[:3, 3] for i, T in enumerate(s.gt_poses())])
    hits = hits[hits[:, 2] > 0.3]
    rr, cc = np.nonzero(cls == 100)
    centres = np.column_stack([x0 + (cc + 0.5) * res, y0 + (h - 1 - rr + 0.5) * res])
    d, _ = cKDTree(hits[:, :2]).query(centres)
    assert np.median(d) < 0.1 and (d < 0.3).mean() > 0.95


def _mcap_messages(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (file,) = path.glob("*.mcap")
    with open(file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(channel.topic, schema.name, message.log_time, msg)
                for schema, channel, message, msg in reader.iter_decoded_messages()]


def test_the_costmap_mcap_loads_with_the_mcap_reader_in_base_link(ran):
    out = ran["out"]
    messages = _mcap_messages(out / "costmaps_mcap")
    topics = {t for t, *_ in messages}
    assert topics == {"/sogm/static", "/sogm/robot_pose"} | {f"/sogm/dynamic/t{h}s" for h in range(5)}
    npz = sorted((out / "costmaps").glob("costmap_*.npz"))
    assert len(npz) == len([m for m in messages if m[0] == "/sogm/static"]) >= 2
    by_stamp = {Nav2Costmap.load_npz(p).stamp: Nav2Costmap.load_npz(p) for p in npz}
    T_lidar = mount()
    minus_one = 0
    for topic, schema, log_time, msg in messages:
        if topic == "/sogm/robot_pose":
            assert schema == "geometry_msgs/msg/PoseStamped" and msg.header.frame_id == "odom"
            continue
        assert schema == "nav_msgs/msg/OccupancyGrid" and msg.header.frame_id == "base_link"
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        cm = min(by_stamp.items(), key=lambda kv: abs(kv[0] - stamp))[1]
        assert abs(cm.stamp - stamp) < 1e-6 and log_time == pytest.approx(stamp * 1e9, abs=1e3)
        info = msg.info
        assert (info.width, info.height) == (95, 95) and info.resolution == pytest.approx(0.12)
        # the grid is centred on the lidar's place on the robot, axis-aligned in the levelled base frame
        o = info.origin
        assert o.position.x == pytest.approx(T_lidar[0, 3] - 47.5 * 0.12, abs=0.01)
        assert o.position.y == pytest.approx(T_lidar[1, 3] - 47.5 * 0.12, abs=0.01)
        assert (o.orientation.z, o.orientation.w) == pytest.approx((0.0, 1.0))
        h = 0.0 if topic == "/sogm/static" else float(topic.split("/t")[-1][:-1])
        layer = cm.static_cost if topic == "/sogm/static" else cm.dynamic_cost[int(round(h / cm.dt))]
        data = np.asarray(msg.data, np.int8).reshape(95, 95)
        np.testing.assert_array_equal(data, nav2_table(layer))
        assert set(np.unique(data)) <= set(range(-1, 101))
        stamp_load = info.map_load_time.sec + info.map_load_time.nanosec * 1e-9
        assert stamp_load == pytest.approx(stamp + h, abs=1e-6)
        minus_one += int((data == -1).sum())
    # the mount turns the lidar's grid by 0.5 rad: the corners of the base-link grid that it leaves are unknown
    assert minus_one > 0
    assert all(cm.frame_id == "base_link" for cm in by_stamp.values())


def test_the_mcap_also_reads_with_rosbags(ran):
    from rosbags.highlevel import AnyReader

    with AnyReader([ran["out"] / "costmaps_mcap"]) as reader:
        conns = [c for c in reader.connections if c.topic == "/sogm/static"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    assert msgs and all(m.header.frame_id == "base_link" and m.data.dtype == np.int8 for m in msgs)


def test_the_summary_names_the_frame_and_says_the_costmaps_are_of_a_trained_session(ran):
    out = ran["out"]
    text = (out / "SUMMARY.md").read_text()
    assert "`base_link`, levelled" in text and "a session the network trained on" in text
    shown = json.loads((out / "costmaps" / "latency.json").read_text())["shown"]
    for picture in ("overview.png", f"costmaps/costmap_{shown:06d}.png"):
        assert f"]({picture})" in text and (out / picture).read_bytes()[:4] == b"\x89PNG"
    assert (out / "run.rrd").stat().st_size > 0
    data = json.loads((out / "summary.json").read_text())
    assert data["split"]["costmaps_trained_on"] and data["costmaps"]["frame_id"] == "base_link"


def test_a_rerun_resumes_and_finds_every_stage_done(ran, capsys):
    capsys.readouterr()
    assert main(ran["argv"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("already done, skipping") == 9
    other = list(ran["argv"])
    other[other.index("--topic") + 1] = "/other"
    assert main(other) == 2  # another recording into the same folder is refused


def test_the_node_code_path_replays_the_bag_to_the_same_costmaps(ran, capsys):
    from sogm.costmap.live import Latencies, replay_bag

    predictor = Predictor.from_run(ran["out"] / "train")
    predictor.trace = False  # a few sweeps: tracing would cost more than it saves
    lat = Latencies()
    got = dict(replay_bag(ran["bag"], predictor, topic="/points", every=EVERY, latencies=lat))
    assert sorted(got) == sorted(int(p.stem[-6:]) for p in (ran["out"] / "costmaps").glob("costmap_*.npz"))
    for i, cm in got.items():  # the clouds decoded from the bag and posed by /tf: the run's costmaps exactly
        want = Nav2Costmap.load_npz(ran["out"] / "costmaps" / f"costmap_{i:06d}.npz")
        # (the log's poses.txt holds the same poses to its text precision: a cell at the lethal threshold may flip)
        np.testing.assert_allclose(cm.dynamic_risk, want.dynamic_risk, atol=1e-3)
        np.testing.assert_allclose(cm.static_risk, want.static_risk, atol=1e-3)
        assert (cm.dynamic_cost != want.dynamic_cost).mean() < 1e-4
        assert (cm.static_cost != want.static_cost).mean() < 1e-3
        np.testing.assert_allclose(cm.robot_pose, want.robot_pose, atol=1e-6)
        assert cm.frame_id == "base_link"
    s = lat.summary()
    assert s["costmaps"] == len(got) and s["total_ms"]["median"] > 0
    with capsys.disabled():
        print(f"\nnode path, tiny network, untraced: {s['total_ms']['median']:.0f} ms per sweep (median of "
              f"{len(got)}; network {s['network_ms']['median']:.0f} ms, costmaps {s['costmap_ms']['median']:.0f} ms)")


def test_sessions_split_and_are_named_by_their_sources(tmp_path):
    from sogm.commands.run import session_ids, split

    (tmp_path / "a").mkdir()
    (tmp_path / "x" / "a").mkdir(parents=True)
    (tmp_path / "drive.bag").write_bytes(b"")
    assert session_ids([tmp_path / "a", tmp_path / "x" / "a", tmp_path / "drive.bag"]) == ["a", "a_2", "drive"]
    one = split(["s"])
    assert one["train"] == ["s"] and one["validation"] is None and one["costmaps"] == "s" and one["costmaps_trained_on"]
    two = split(["m", "r"])
    assert two["train"] == ["m"] and two["validation"] == two["costmaps"] == "r" and not two["costmaps_trained_on"]
    four = split(["a", "b", "c", "d"])
    assert four["train"] == ["a", "b"] and four["validation"] == "c" and four["costmaps"] == four["test"] == "d"


def test_given_weights_make_a_run_folder(ran, tmp_path):
    from sogm.commands.run import install_weights
    from sogm.core.errors import SogmError

    trained = ran["out"] / "train"
    for weights in (trained, trained / "checkpoints" / "last.pt"):
        run = tmp_path / weights.name
        info = install_weights(weights, run)
        assert info["global_step"] == 2 and (run / "checkpoints" / "best.pt").is_file()
        assert Predictor.run_config(run) == Predictor.run_config(trained)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SogmError, match="cannot read the weights"):
        install_weights(tmp_path / "junk.pt", tmp_path / "r3")
    with pytest.raises(SogmError, match="shipped weights: "):
        install_weights(tmp_path / "nowhere.pt", tmp_path / "r4")


def test_exported_weights_load_without_unpickling_and_predict_as_the_run(ran, tmp_path):
    """`sogm export` writes the run's weights as plain tensors: torch.load(weights_only=True) reads them, they
    hold the run's config and what --about said, and a run folder made from them predicts as the run does."""
    import torch

    from sogm.commands.run import install_weights

    trained = ran["out"] / "train"
    (tmp_path / "about.json").write_text(json.dumps({"trained_on": "test bag"}))
    assert main(["export", str(trained), str(tmp_path / "w.pt"), "--about", str(tmp_path / "about.json")]) == 0
    ck = torch.load(tmp_path / "w.pt", weights_only=True)
    assert ck["about"] == {"trained_on": "test bag"} and ck["global_step"] == 2 and "optimizer" not in ck
    info = install_weights(tmp_path / "w.pt", tmp_path / "run")
    assert info["about"] == {"trained_on": "test bag"}
    a, b = Predictor.from_run(trained), Predictor.from_run(tmp_path / "run")
    for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values()):
        assert torch.equal(x, y)
    assert main(["export", str(tmp_path / "nothing"), str(tmp_path / "x.pt")]) == 2
