"""Risk maps and nav2 costmaps from SOGMs."""

from __future__ import annotations

import numpy as np
import pytest

import sogm.commands.costmap as costmap_command
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.costmap import (
    INSCRIBED,
    LETHAL,
    NO_INFORMATION,
    Nav2Costmap,
    RiskConfig,
    compute_risk,
    hysteresis,
    radial_kernel,
    temporal_kernel,
)

H = GridConfig().size


def _sogm(wall_row=10, person_path=True):
    s = np.zeros((41, 3, H, H), np.float32)
    s[:, 0, wall_row, :] = 1.0
    if person_path:
        for t in range(41):
            c = 20 + t
            s[t, 2, 45:49, c:c + 4] = 0.9
    return s


def test_hysteresis_thresholds_and_continuity():
    p = np.linspace(0, 1, 1001)
    h = hysteresis(p)
    assert np.all(h[p <= 0.15] == 0)
    assert np.allclose(h[p >= 0.2], p[p >= 0.2], atol=1e-6)
    assert np.all(np.diff(h) >= -1e-7) and np.max(np.abs(np.diff(h))) < 0.01  # monotone, no jump


def test_kernels_follow_the_cubic_falloff():
    k = radial_kernel(1.1, 0.12)
    assert k.shape == (19, 19) and k[9, 9] == 1.0
    assert k[9, 9 + 5] == pytest.approx((1 - 0.6 / 1.1) ** 3, rel=1e-5)
    assert k[0, 0] == 0.0
    kt = temporal_kernel(1.0, 0.1)
    assert kt.shape == (21,) and kt[0] == 0 and kt[10] == 1 and kt[15] == pytest.approx(0.125)


def test_static_risk_reads_one_at_a_wall_and_falls_off_with_the_static_radius():
    m = compute_risk(_sogm(person_path=False))
    assert m.static.shape == (H, H) and m.dynamic.shape == (41, H, H)
    assert m.static[10, 47] == pytest.approx(1.0, abs=1e-4)
    col = m.static[10:, 47]
    assert np.all(np.diff(col[:12]) <= 1e-6)  # decreasing away from the wall
    assert col[10] == 0.0 and col[8] > 0  # zero beyond 1.1 m (9 cells), positive inside
    assert m.dynamic.max() == 0.0


def test_dynamic_risk_follows_the_person_and_combines_low_and_high_terms():
    s = _sogm()
    m = compute_risk(s)
    for t in (0, 20, 40):
        r = m.dynamic[t]
        peak = np.unravel_index(np.argmax(r), r.shape)
        assert abs(peak[1] - (21.5 + t)) <= 2 and abs(peak[0] - 46.5) <= 1
    assert m.dynamic.max() <= 1.0 and m.dynamic.max() > 0.4  # the high term dominates near the person
    weak = s.copy()
    weak[:, 2] = np.minimum(weak[:, 2], 0.3)  # below the high threshold: only the low term, capped at 0.4
    assert compute_risk(weak).dynamic.max() <= 0.4 + 1e-6
    faint = s.copy()
    faint[:, 2] *= 0.15 / 0.9  # below the hysteresis: no risk at all
    assert compute_risk(faint).dynamic.max() == 0.0


def test_parameters_are_configurable():
    s = _sogm()
    wide = compute_risk(s, RiskConfig(static_radius=2.0))
    assert wide.static[10 + 14, 47] > 0 and compute_risk(s).static[10 + 14, 47] == 0


def test_nav2_values_and_npz_round_trip(tmp_path):
    m = compute_risk(_sogm(), pose=np.array([1.0, 2.0, np.pi / 2]), stamp=12.5)
    unknown = np.zeros((H, H), bool)
    unknown[-3:] = True
    c = Nav2Costmap.from_risk(m, unknown=unknown)
    assert c.static_cost.dtype == np.uint8 and c.dynamic_cost.shape == (41, H, H)
    assert np.all(c.static_cost[10, :] == LETHAL)
    assert np.all(c.static_cost[11:13, :] == INSCRIBED) and np.all(c.static_cost[13, 5:-5] < INSCRIBED)
    assert np.all(c.static_cost[-3:] == NO_INFORMATION)
    free = (c.static_cost < INSCRIBED)
    assert np.allclose(c.static_cost[free], np.rint(m.static[free] * 252), atol=0)
    assert LETHAL in c.dynamic_cost[0, 45:49, 20:24]
    # origin: outer corner of cell (0, 0); cell (r, c) centre x = (c - 47) dl in the robot frame
    assert np.allclose(c.origin, [-47.5 * 0.12, -47.5 * 0.12, 0])
    assert np.allclose(c.origin_world, [1.0 + 47.5 * 0.12, 2.0 - 47.5 * 0.12, np.pi / 2])
    c.save_npz(tmp_path / "c.npz")
    c.save_png(tmp_path / "c.png")
    back = Nav2Costmap.load_npz(tmp_path / "c.npz")
    assert np.array_equal(back.dynamic_cost, c.dynamic_cost) and back.stamp == 12.5 and back.frame_id == "base_link"
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("bad", [np.zeros((41, 2, H, H)), np.full((41, 3, H, H), 1.5), np.full((41, 3, H, H), np.nan)])
def test_bad_sogms_raise(bad):
    with pytest.raises(SogmError):
        compute_risk(bad)


def test_costmap_cli_from_a_precomputed_sogm(tmp_path):
    from sogm.cli import main

    np.savez(tmp_path / "s.npz", sogm=_sogm())
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(tmp_path / "out")]) == 0
    c = Nav2Costmap.load_npz(tmp_path / "out" / "costmap_000000.npz")
    assert c.dynamic_cost.shape == (41, H, H)
    assert (tmp_path / "out" / "costmap_000000.png").exists()
    np.savez(tmp_path / "bad.npz", other=np.zeros(3))
    assert main(["costmap", "--sogm", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "o2")]) == 2


def test_costmap_cli_with_a_run_reads_the_runs_window_of_frames_and_their_poses(tmp_path, monkeypatch, capsys):
    import types

    from sogm.cli import main
    from sogm.data.log import Frame, Log

    log = Log(tmp_path / "log", create=True)
    s = log.new_session("s1", {"role": "run"})
    poses = np.repeat(np.eye(4)[None], 4, 0)
    poses[:, 0, 3] = np.arange(4) * 0.1
    for i in range(4):
        s.write_frame(Frame(100.0 + 0.1 * i, np.random.default_rng(i).normal(size=(50, 3)).astype(np.float32)))
    s.write_poses(100.0 + 0.1 * np.arange(4), poses)
    seen = {}

    class FakePredictor:  # stands in for a trained run: records what the CLI hands it
        window = 3  # sweeps the run was trained on
        history = ()
        tracked = False

        @classmethod
        def run_config(cls, run):
            from sogm.core.grid import GridConfig
            return types.SimpleNamespace(grid=GridConfig(n_input_frames=cls.window, history_steps=cls.history,
                                                         track_velocity=cls.tracked))

        @classmethod
        def from_run(cls, run):
            seen["run"] = run
            return cls()

        def predict_frames(self, frames, poses, tracks=None):
            seen["stamps"] = [None if f is None else f.stamp for f in frames]
            seen["x"] = poses[:, 0, 3].tolist()
            return _sogm()

        def for_risk(self, probs):
            return probs

    # a stand-in for the trained run, so the test needs none
    monkeypatch.setattr(costmap_command, "Predictor", FakePredictor)

    def costmap(session: str, *args: str) -> int:
        return main(["costmap", "myrun", str(log.root), "--session", session, *args])

    assert costmap("s1", "--index", "3", "--no-png", "--out", str(tmp_path / "o")) == 0
    assert seen["run"] == "myrun" and seen["stamps"] == pytest.approx([100.1, 100.2, 100.3])
    assert seen["x"] == pytest.approx([0.1, 0.2, 0.3])
    c = Nav2Costmap.load_npz(tmp_path / "o" / "costmap_000003.npz")  # named by the frame index
    assert c.stamp == pytest.approx(100.3) and np.allclose(c.robot_pose, [0.3, 0, 0])
    seen.clear()
    assert costmap("s1", "--index", "1", "--out", str(tmp_path / "o2")) == 2
    assert "each of the 2 steps" in capsys.readouterr().err and not seen  # refused before the run is loaded
    FakePredictor.window = 5  # a run trained on 0.4 s: frame 3 has only 3 earlier frames
    assert costmap("s1", "--index", "3", "--out", str(tmp_path / "o4")) == 2
    assert "each of the 4 steps" in capsys.readouterr().err and not seen
    FakePredictor.window, FakePredictor.history = 3, (5, 3)  # history sweeps before the session are None
    assert costmap("s1", "--index", "3", "--no-png", "--out", str(tmp_path / "o5")) == 0
    assert seen["stamps"][0] is None and seen["stamps"][1:] == pytest.approx([100.0, 100.1, 100.2, 100.3])

    # a 20 Hz lidar: the window is chosen by stamp, every other sweep, as in training
    fast = log.new_session("s20", {"role": "run"})
    for i in range(7):
        fast.write_frame(Frame(200.0 + 0.05 * i, np.random.default_rng(i).normal(size=(50, 3)).astype(np.float32)))
    fast.write_poses(200.0 + 0.05 * np.arange(7), np.repeat(np.eye(4)[None], 7, 0))
    FakePredictor.window, FakePredictor.history = 3, ()
    assert costmap("s20", "--index", "6", "--no-png", "--out", str(tmp_path / "o20")) == 0
    assert seen["stamps"] == pytest.approx([200.1, 200.2, 200.3])
    seen.clear()
    # a run that reads tracked velocities needs labelled points to track: the log's own poses have none
    FakePredictor.tracked = True
    assert costmap("s1", "--index", "3", "--out", str(tmp_path / "o6")) == 2
    assert "--poses annotation" in capsys.readouterr().err and not (tmp_path / "o6").exists()
    FakePredictor.tracked = False
    seen.clear()
    # a session the log does not have: named, nothing is loaded or written
    assert main(["costmap", "myrun", str(tmp_path / "log"), "--session", "s9", "--out", str(tmp_path / "o3")]) == 2
    err = capsys.readouterr().err
    assert "s9" in err and not seen and not (tmp_path / "o3").exists()
    # every N-th frame
    assert costmap("s1", "--every", "3", "--no-png", "--out", str(tmp_path / "o7")) == 0
    assert sorted(p.name for p in (tmp_path / "o7").iterdir()) == ["costmap_000003.npz"]  # frame 0 has no window


# ---- the costmaps' frame: the lidar-centred SOGM through the mount, in the levelled base frame ------------------
def _pose(x=0.0, y=0.0, z=0.0, yaw=0.0, pitch=0.0):
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.0, pitch, yaw]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def test_without_a_mount_the_costmaps_are_those_of_the_lidar_grid():
    from sogm.costmap.frames import costmap_in_base

    s = _sogm()
    world = _pose(1.0, 2.0, 0.6, yaw=0.4)
    cm = costmap_in_base(s, world, None, stamp=3.0)
    ref = Nav2Costmap.from_risk(compute_risk(s, stamp=3.0, pose=np.array([1.0, 2.0, 0.4])))
    np.testing.assert_array_equal(cm.static_cost, ref.static_cost)
    np.testing.assert_array_equal(cm.dynamic_cost, ref.dynamic_cost)
    np.testing.assert_allclose(cm.origin, ref.origin)
    np.testing.assert_allclose(cm.robot_pose, [1.0, 2.0, 0.4])
    assert cm.frame_id == "base_link"


def test_a_mount_offset_moves_the_origin_and_a_turned_mount_turns_the_grid():
    from sogm.costmap.frames import costmap_in_base

    s = _sogm()
    ref = costmap_in_base(s, np.eye(4))
    mount = _pose(0.3, -0.2, 0.5)
    world_base = _pose(4.0, 1.0, 0.0, yaw=1.0)
    cm = costmap_in_base(s, world_base @ mount, mount, frame_id="base_footprint")
    np.testing.assert_array_equal(cm.static_cost, ref.static_cost)  # same cells; the grid sits at the lidar
    np.testing.assert_allclose(cm.origin, ref.origin + [0.3, -0.2, 0.0])
    np.testing.assert_allclose(cm.robot_pose, [4.0, 1.0, 1.0])  # the base frame's pose, not the lidar's
    assert cm.frame_id == "base_footprint"
    # the lidar turned 90 degrees to the left on the robot: its x axis is the robot's y axis
    cm = costmap_in_base(s, _pose(yaw=np.pi / 2), _pose(yaw=np.pi / 2))
    np.testing.assert_allclose(cm.static_risk, np.rot90(ref.static_risk, -1), atol=1e-5)
    np.testing.assert_allclose(cm.dynamic_risk, np.rot90(ref.dynamic_risk, -1, axes=(1, 2)), atol=1e-5)
    assert LETHAL in cm.dynamic_cost[0, 20:24, 45:49]  # the person at lidar x < 0 ... now at robot y < 0
    assert NO_INFORMATION not in cm.static_cost  # a quarter turn maps the square onto itself
    # at 30 degrees the corners of the robot's grid see nothing of the lidar's
    cm = costmap_in_base(s, _pose(yaw=np.pi / 6), _pose(yaw=np.pi / 6))
    assert np.all(cm.static_cost[0, 0] == NO_INFORMATION) and np.all(cm.dynamic_cost[:, 0, 0] == NO_INFORMATION)
    assert cm.static_cost[H // 2, H // 2] != NO_INFORMATION


def test_the_costmaps_are_levelled():
    from sogm.costmap.frames import costmap_in_base, level

    s = _sogm()
    tilted = _pose(0.0, 0.0, 0.5, pitch=np.radians(25))  # a lidar pitched down on a level robot
    cm = costmap_in_base(s, tilted, tilted)
    assert cm.origin[2] == 0 and np.allclose(cm.robot_pose, 0)
    # the lidar's x-y plane is tilted: its rows of cells land closer together on the floor plane, so the wall
    # at lidar y = (10 - 47) dl stays there, and the person's cells along x move in by cos(25 deg)
    assert np.all(cm.static_cost[10, 20:-20] == LETHAL)
    np.testing.assert_allclose(level(_pose(1, 2, 3, yaw=0.3, pitch=0.2)), _pose(1, 2, 3, yaw=0.3), atol=1e-12)


def test_occupancy_grid_values_follow_nav2():
    from sogm.costmap.ros_export import occupancy_values

    v = occupancy_values(np.arange(256, dtype=np.uint8))
    assert v.dtype == np.int8
    assert (v[0], v[1], v[126], v[252], v[253], v[254], v[255]) == (0, 1, 49, 98, 99, 100, -1)
    assert np.all(np.diff(v[:255].astype(int)) >= 0) and v[:253].max() == 98


def test_costmap_mcap_round_trip_with_rosbags(tmp_path):
    from rosbags.highlevel import AnyReader

    from sogm.costmap.ros_export import layer_topic, occupancy_values, write_costmap_mcap

    cm = Nav2Costmap.from_risk(compute_risk(_sogm(), stamp=100.25, pose=np.array([1.0, -1.0, 0.5])))
    cm.static_cost = np.arange(H * H).reshape(H, H).astype(np.uint8)  # every value
    counts = write_costmap_mcap(tmp_path / "cm", [cm], horizons=(0.0, 1.5, 9.0), world_frame="map")
    assert counts == {"/sogm/static": 1, layer_topic(0.0): 1, layer_topic(1.5): 1, "/sogm/robot_pose": 1}
    assert layer_topic(1.5) == "/sogm/dynamic/t1_5s"  # no layer 9 s ahead: the SOGM ends at 4 s
    with AnyReader([tmp_path / "cm"]) as reader:
        msgs = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    grid = msgs["/sogm/static"]
    assert grid.header.frame_id == "base_link" and (grid.info.width, grid.info.height) == (H, H)
    assert grid.header.stamp.sec == 100 and grid.header.stamp.nanosec == 250_000_000
    np.testing.assert_array_equal(grid.data, occupancy_values(cm.static_cost).ravel())
    assert grid.info.origin.position.x == pytest.approx(-47.5 * 0.12)
    later = msgs[layer_topic(1.5)]
    assert later.info.map_load_time.sec == 101 and later.info.map_load_time.nanosec == 750_000_000
    np.testing.assert_array_equal(later.data, occupancy_values(cm.dynamic_cost[15]).ravel())
    p = msgs["/sogm/robot_pose"]
    assert p.header.frame_id == "map" and (p.pose.position.x, p.pose.position.y) == (1.0, -1.0)


def test_nav2_map_files(tmp_path):
    import yaml
    from PIL import Image

    from sogm.costmap.ros_export import Map2D, write_nav2_map

    pixels = np.full((4, 6), 205, np.uint8)
    pixels[0, 0], pixels[3, 5] = 0, 254  # row 0 is the lowest y
    write_nav2_map(tmp_path, Map2D(pixels, np.array([-1.0, 2.0]), 0.05))
    meta = yaml.safe_load((tmp_path / "map.yaml").read_text())
    assert meta == {"image": "map.pgm", "mode": "trinary", "resolution": 0.05, "origin": [-1.0, 2.0, 0.0],
                    "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.1}
    img = np.asarray(Image.open(tmp_path / "map.pgm"))
    assert img.shape == (4, 6) and img[-1, 0] == 0 and img[0, -1] == 254  # the image's last row is the origin's


def test_costmap_cli_applies_the_sessions_mount(tmp_path, monkeypatch):
    import types

    from sogm.cli import main
    from sogm.data.log import Frame, Log

    log = Log(tmp_path / "log", create=True)
    mount = _pose(0.3, 0.1, 0.4)
    s = log.new_session("s1", {"role": "run", "T_base_lidar": mount.tolist(),
                               "frame_ids": {"lidar": "velodyne", "base": "base_link", "odometry": "odom"}})
    for i in range(3):
        s.write_frame(Frame(100.0 + 0.1 * i, np.random.default_rng(i).normal(size=(50, 3)).astype(np.float32)))
    s.write_poses(100.0 + 0.1 * np.arange(3), np.repeat((_pose(2.0, 0.0, 0.0) @ mount)[None], 3, 0))

    class FakePredictor:
        @classmethod
        def run_config(cls, run):
            return types.SimpleNamespace(grid=GridConfig())

        @classmethod
        def from_run(cls, run):
            return cls()

        def predict_frames(self, frames, poses, tracks=None):
            return _sogm()

        def for_risk(self, probs):
            return probs

    monkeypatch.setattr(costmap_command, "Predictor", FakePredictor)
    assert main(["costmap", "run", str(log.root), "--session", "s1", "--no-png", "--out", str(tmp_path / "o"),
                 "--mcap", str(tmp_path / "mcap")]) == 0
    c = Nav2Costmap.load_npz(tmp_path / "o" / "costmap_000002.npz")
    np.testing.assert_allclose(c.origin, [0.3 - 47.5 * 0.12, 0.1 - 47.5 * 0.12, 0.0])
    np.testing.assert_allclose(c.robot_pose, [2.0, 0.0, 0.0], atol=1e-9)
    assert (tmp_path / "mcap" / "metadata.yaml").exists()
