"""The simulator: log layout, ground truth, determinism, realism constraints, interactive API."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.data.log import Log
from sogm.simulator import ROBOT_RADIUS, Simulation, World, simulate


def _labels(session) -> np.ndarray:
    return np.concatenate([session.gt_labels(i) for i in range(len(session))])


def _interp_poses(session, i: int, t: np.ndarray) -> np.ndarray:
    """True pose at stamp + t for the points of frame i (xy, yaw interpolated between frames)."""
    P = session.gt_poses()
    j = min(i + 1, len(P) - 1)
    a = t / 0.1 if j > i else np.zeros_like(t)
    xy = P[i, :2, 3][None] + a[:, None] * (P[j, :2, 3] - P[i, :2, 3])[None]
    y0, y1 = np.arctan2(P[i, 1, 0], P[i, 0, 0]), np.arctan2(P[j, 1, 0], P[j, 0, 0])
    yaw = y0 + a * ((y1 - y0 + np.pi) % (2 * np.pi) - np.pi)
    return xy, yaw


def test_log_layout_and_label_lengths(tiny_log):
    ids = tiny_log.session_ids()
    assert ids == ["s00_map", "s01_run"]
    assert [s.role for s in tiny_log.sessions()] == ["map", "run"]
    for s in tiny_log.sessions():
        meta = s.meta
        for k in ("name", "rings", "vfov_deg", "rate_hz", "min_range", "max_range", "height", "azimuth_step_deg"):
            assert k in meta["sensor"], k
        assert len(s) == 20
        assert s.poses() is None, "true poses must not be visible to the pipeline by default"
        assert s.gt_poses().shape == (20, 4, 4)
        for i in range(len(s)):
            f = s.read_frame(i)
            lab = s.gt_labels(i)
            assert lab.dtype == np.uint8 and lab.shape == (len(f),)
            assert set(np.unique(lab)) <= {1, 2, 3, 4}
            assert f.time is not None and f.ring is not None and f.intensity is not None
        a = np.load(s.root / "gt" / "agents.npz")
        T, A = a["xy"].shape[:2]
        assert a["t"].shape == (T,) and a["vel"].shape == (T, A, 2) and a["present"].shape == (T, A)
        assert a["radius"].shape == (A,) and a["height"].shape == (A,)
        assert T > 20 and np.all(np.diff(a["t"]) > 0)  # tracks run on past the last frame
        assert np.isclose(a["t"][0], s.stamps[0])
        World.load(s.root / "gt" / "world.json")
    assert np.all(np.diff(tiny_log.session("s01_run").stamps) > 0.099)


def test_all_four_classes_in_run_sessions(tiny_log):
    counts = np.bincount(_labels(tiny_log.session("s01_run")), minlength=5)
    assert np.all(counts[1:] > 0), counts
    assert counts[Label.DYNAMIC] > 200, counts  # people are seen, not just grazed
    assert tiny_log.session("s00_map").meta["people"] <= 2  # the mapping session is nearly empty


@pytest.mark.parametrize("layout", ["office", "atrium", "hub", "warehouse"])
def test_layout_families_give_all_classes(tmp_path, layout):
    log = simulate(tmp_path, sessions=2, frames=4, seed=7, layout=layout, progress=False)
    run = log.session("s01_run")
    assert run.meta["layout"] == layout
    assert np.all(np.bincount(_labels(run), minlength=5)[1:] > 0)


def test_same_arguments_give_identical_bytes(tmp_path):
    a = simulate(tmp_path / "a", sessions=2, frames=3, seed=11, progress=False, with_poses=True)
    b = simulate(tmp_path / "b", sessions=2, frames=3, seed=11, progress=False, with_poses=True)
    files = sorted(p.relative_to(a.root) for p in a.root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b.root) for p in b.root.rglob("*") if p.is_file())
    assert any(str(f).endswith(".ply") for f in files)
    match, mismatch, errors = filecmp.cmpfiles(a.root, b.root, [str(f) for f in files], shallow=False)
    assert not mismatch and not errors
    # poses given: poses.txt is a copy of the truth
    s = a.session("s01_run")
    assert np.allclose(s.poses(), s.gt_poses())
    c = simulate(tmp_path / "c", sessions=1, frames=1, seed=12, progress=False)
    assert not filecmp.cmp(a.session("s00_map").frame_path(0), c.session("s00_map").frame_path(0), shallow=False)


def test_people_heights_speeds_and_shapes(tiny_log):
    s = tiny_log.session("s01_run")
    a = np.load(s.root / "gt" / "agents.npz")
    assert a["xy"].shape[1] >= 5
    assert np.all((a["height"] >= 1.5) & (a["height"] <= 1.9))
    speed = np.linalg.norm(a["vel"], axis=-1)
    assert speed.max() <= 1.6 + 1e-6
    walking = speed[speed > 0.3]
    assert len(walking) and 0.5 <= np.median(walking) <= 1.6
    # dynamic points, in the world: on bodies between the ground and the tallest head
    P = s.gt_poses()
    z = []
    for i in range(len(s)):
        f, lab = s.read_frame(i), s.gt_labels(i)
        z.append((f.points[lab == Label.DYNAMIC] @ P[i, :3, :3].T + P[i, :3, 3])[:, 2])
    z = np.concatenate(z)
    assert z.min() > -0.1 and z.max() < 1.95 and np.ptp(z) > 0.8
    # each dynamic point names its person; it lies on that person's track (within a body's reach)
    for i in range(0, len(s), 5):
        f, lab = s.read_frame(i), s.gt_labels(i)
        who = np.load(s.root / "gt" / "instances" / f"{s.stamps[i]:.6f}.npy")
        assert who.shape == lab.shape and np.all((who >= 0) == (lab == Label.DYNAMIC))
        w = (f.points[who >= 0] @ P[i, :3, :3].T + P[i, :3, 3])[:, :2]
        d = np.linalg.norm(w - a["xy"][i, who[who >= 0]], axis=1)
        assert len(d) == 0 or d.max() < 0.6


def test_robot_path_is_smooth_and_collision_free(tiny_log):
    for s in tiny_log.sessions():
        a = np.load(s.root / "gt" / "agents.npz")
        P = s.gt_poses()
        gap = np.linalg.norm(a["xy"][: len(P)] - P[:, None, :2, 3], axis=-1) - a["radius"] - ROBOT_RADIUS
        assert gap.min() > -0.02, "people walk around the robot, not through it"
        world = World.load(s.root / "gt" / "world.json")
        P = s.gt_poses()
        xy = P[:, :2, 3]
        assert world.clearance(xy).min() > ROBOT_RADIUS
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
        assert 0.5 <= np.median(v) <= 1.2 and v.max() <= 1.25, v
        yaw = np.unwrap(np.arctan2(P[:, 1, 0], P[:, 0, 0]))
        assert np.abs(np.diff(yaw)).max() / 0.1 < 1.5  # rad/s: no spinning on the spot
        assert np.allclose(P[:, 2, 3], s.meta["sensor"]["height"])


@pytest.mark.parametrize("layout", ["office", "hub"])
def test_long_autopilot_tours_are_smooth(layout):
    """60 s tours (hub worlds are trees of dead ends): no spinning, cruising speed, clear of obstacles."""
    sim = Simulation(seed=2, crowd="NONE", session_index=1, autopilot=True, duration=60.0, layout=layout)
    xy, yaw = sim.trajectory.at(np.arange(0.0, 60.0, 0.1))
    v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
    w = np.abs(np.diff(yaw)) / 0.1
    assert sim.trajectory.duration >= 60.0
    assert v.max() <= 1.2 + 1e-6 and np.mean(v >= 0.5) > 0.8  # slower only in tight corners and turn-arounds
    assert w.max() < 1.6
    assert sim.world.clearance(xy).min() > ROBOT_RADIUS


def test_movable_objects_change_between_sessions_permanent_do_not(tiny_log):
    w0, w1 = (json.loads((s.root / "gt" / "world.json").read_text()) for s in tiny_log.sessions())
    perm = lambda w: [t for t in w["things"] if t["label"] == Label.PERMANENT]  # noqa: E731
    mov = lambda w: {(t["uid"], tuple(np.round(t["footprint"][1:3], 3)))  # noqa: E731
                     for t in w["things"] if t["label"] == Label.MOVABLE}
    assert perm(w0) == perm(w1)
    m0, m1 = mov(w0), mov(w1)
    assert m0 and m1 and m0 != m1
    assert {u for u, _ in m0} - {u for u, _ in m1}, "some object is removed or moved"


def test_rolling_sweep_times_and_geometry(tiny_log):
    s = tiny_log.session("s01_run")
    world = World.load(s.root / "gt" / "world.json")
    rings = s.meta["sensor"]["rings"]
    errs_own, errs_stamp = [], []
    for i in range(0, len(s) - 1, 4):
        f, lab = s.read_frame(i), s.gt_labels(i)
        assert f.time.min() >= 0 and f.time.max() < 0.1 and np.all(np.diff(f.time) >= 0)
        assert f.time.max() > 0.09  # the sweep covers the whole period
        assert f.ring.max() < rings
        wall = (lab == Label.PERMANENT) & (f.points[:, 2] > -0.3) & (f.points[:, 2] < 1.0)
        xy, yaw = _interp_poses(s, i, f.time[wall].astype(float))
        p = f.points[wall]
        c, sn = np.cos(yaw), np.sin(yaw)
        wx = np.stack([xy[:, 0] + c * p[:, 0] - sn * p[:, 1], xy[:, 1] + sn * p[:, 0] + c * p[:, 1]], 1)
        errs_own.append(np.abs(world.clearance(wx)))
        P = s.gt_poses()[i]
        errs_stamp.append(np.abs(world.clearance((p @ P[:3, :3].T + P[:3, 3])[:, :2])))
    own, stamp = np.concatenate(errs_own), np.concatenate(errs_stamp)
    # points lie on the walls when placed with the pose at their own time (noise ~1.5 cm) ...
    assert np.median(own) < 0.02 and np.quantile(own, 0.95) < 0.06
    # ... and less well with the pose at the stamp: the sweep really rolls with the robot
    assert np.median(stamp) > np.median(own)


def test_presets():
    for preset, rings, lo, hi in (("vlp32", 32, -25, 15), ("os0-64", 64, -45, 45), ("hdl64", 64, -24.33, 2.0)):
        sim = Simulation(seed=1, preset=preset, crowd="LOW", session_index=1)
        f = sim.step((0.5, 0.0))
        assert sim.preset.rings == rings and sim.preset.meta()["vfov_deg"] == [lo, hi]
        assert f.ring.max() == rings - 1 and len(f) > 0.3 * rings * sim.preset.columns
        r = np.linalg.norm(f.points, axis=1)
        assert r.min() >= sim.preset.min_range - 5 * sim.preset.range_sigma and r.max() <= sim.preset.max_range + 0.1
        assert len(sim.last_labels) == len(f)
        # each point lies on its ring's cone (the meta's elevation table is the truth)
        el = np.rad2deg(np.arctan2(f.points[:, 2], np.linalg.norm(f.points[:, :2], axis=1)))
        table = np.array(sim.preset.meta()["elevations_deg"])
        assert np.abs(el - table[f.ring]).max() < 1e-3
    with pytest.raises(SogmError):
        Simulation(preset="hdl32")


def test_glass_lets_most_rays_through_and_windows_none():
    from sogm.simulator.lidar import Lidar, get_preset
    from sogm.simulator.robot import poses_from_xy_yaw
    from sogm.simulator.world import Part, Thing

    glass = Thing("glass", int(Label.PERMANENT), 0.05, [Part(3.0, 0.0, 0.0, 3.0, 0.1, 3.0)],
                  ("box", 3.0, 0.0, 0.1, 3.0, 0.0), transmit=0.8)
    wall = Thing("wall", int(Label.PERMANENT), 0.6, [Part(6.0, 0.0, 0.0, 3.0, 0.1, 3.0)],
                 ("box", 6.0, 0.0, 0.1, 3.0, 0.0))
    world = World("test", (-1.0, -4.0, 7.0, 4.0), [glass, wall], None, 0.3)
    lidar = Lidar(get_preset("vlp32"), world)
    C = lidar.preset.columns
    poses = poses_from_xy_yaw(np.zeros((C, 2)), np.zeros(C), 0.6)
    sw = lidar.sweep(poses, None, np.random.default_rng(0))
    ahead = (np.abs(np.arctan2(sw.points[:, 1], sw.points[:, 0])) < 0.3) & (sw.points[:, 2] > -0.3)
    on_glass = np.abs(sw.points[ahead, 0] - 2.9) < 0.1
    behind = np.abs(sw.points[ahead, 0] - 5.9) < 0.1
    assert behind.sum() > 2.5 * on_glass.sum() > 0  # most pass (80 %); the pane returns some, head-on
    assert np.all(sw.labels[ahead][behind] == Label.PERMANENT)


def test_more_people_than_world_things_are_rendered():
    # a person's hit carries its person index; crowds larger than the world's thing list once crashed the sweep
    n_things = len(Simulation(seed=2, crowd="NONE", session_index=1).world.things)
    sim = Simulation(seed=2, n_people=n_things + 8, session_index=1)
    frame = sim.step((0.0, 0.0))
    assert (sim.last_labels == Label.DYNAMIC).sum() > 0 and len(frame.points) == len(sim.last_labels)


def test_interactive_stepping_and_people_react_to_robot():
    sim = Simulation(seed=2, crowd="HIGH", session_index=1)
    x0 = sim.robot_pose[:2, 3].copy()
    yaw0 = np.arctan2(sim.robot_pose[1, 0], sim.robot_pose[0, 0])
    f = sim.step((1.0, 0.0))
    assert np.allclose(sim.robot_pose[:2, 3] - x0, 0.1 * np.array([np.cos(yaw0), np.sin(yaw0)]), atol=1e-6)
    assert f.stamp < sim.stamp and len(f) == len(sim.last_labels)
    occ, origin = sim.occupancy_grid(0.2, inflate=ROBOT_RADIUS)
    assert occ.dtype == bool and occ.ndim == 2 and origin.shape == (2,)
    ag = sim.agents()
    assert ag["xy"].shape == ag["vel"].shape == (sim.n_people, 2) and sim.n_people >= 10
    assert isinstance(sim.collides(), bool) and np.isfinite(sim.min_clearance())
    assert sim.goal.shape == (2,)
    # the robot stands still among a dense crowd for 10 s: nobody walks into it
    gaps = []
    for _ in range(100):
        sim.step((0.0, 0.0), render=False)
        a = sim.agents()
        gaps.append(np.min(np.linalg.norm(a["xy"] - sim.robot_pose[:2, 3], axis=1) - a["radius"]) - ROBOT_RADIUS)
    assert min(gaps) > -0.05
    # look-ahead of the true future leaves the simulation exactly where it was
    here = sim.robot_pose[:2, 3]
    future = sim.future_people(np.repeat(here[None], 5, 0))
    before = sim.agents()["xy"]
    for k in range(5):
        sim.step((0.0, 0.0), render=False)
        assert np.allclose(sim.agents()["xy"], future[k])
    assert not np.allclose(before, future[-1])
    sim.reset()
    assert np.allclose(sim.robot_pose[:2, 3], x0)
    with pytest.raises(SogmError):
        sim.step((0.1, 0.0), dt=0.2)
    with pytest.raises(SogmError):
        sim.step(None)


def test_cli_and_bad_arguments(tmp_path, capsys):
    png = tmp_path / "overview.png"
    assert main(["simulate", "--out", str(tmp_path / "log"), "--sessions", "1", "--frames", "2", "--quiet",
                 "--overview", str(png)]) == 0
    assert len(Log(tmp_path / "log").session("s00_map")) == 2
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a rerun with the same arguments skips finished work; other arguments are refused
    assert main(["simulate", "--out", str(tmp_path / "log"), "--sessions", "1", "--frames", "2", "--quiet"]) == 0
    assert main(["simulate", "--out", str(tmp_path / "log"), "--sessions", "1", "--frames", "3", "--quiet"]) == 2
    assert "other arguments" in capsys.readouterr().err
    assert main(["simulate", "--out", str(tmp_path / "x"), "--frames", "0", "--quiet"]) == 2
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path / "x"), "--preset", "nope"])
    (tmp_path / "afile").write_text("x")
    assert main(["simulate", "--out", str(tmp_path / "afile"), "--frames", "1", "--quiet"]) == 2
    bad = tmp_path / "world.json"
    bad.write_text("{not json")
    with pytest.raises(SogmError, match="world.json"):
        World.load(bad)
    with pytest.raises(SogmError):
        Simulation(crowd="PACKED")


def test_each_slice_of_the_rolling_sweep_casts_whole_bodies_and_sees_the_people_near_it():
    # people are posed per slice of the sweep; each slice's copies of the bodies sit in their own height band.
    # The band once followed the vertex order, which is by body part, so most bodies were split across bands
    # and people in all but the first slices went unseen (a robot drove through a person standing 1 m ahead)
    from sogm.simulator.body import people_mesh
    from sogm.simulator.lidar import BAND

    sim = Simulation(seed=2, crowd="HIGH", session_index=1)
    sim.step((0.0, 0.0), render=False)
    xy, yaw = sim._motion((0.0, 0.0))
    batch = sim._people_batch(xy, yaw)
    band = np.floor(batch.vertices[batch.triangles.astype(np.int64), 2] / BAND).astype(int)  # (F, 3)
    assert (band == band[:, :1]).all()
    one_body = len(people_mesh(np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.zeros(1), np.ones(1), np.ones(1))[1])
    copies, triangles = np.unique(np.stack([band[:, 0], batch.owner], 1), axis=0, return_counts=True)
    assert (triangles == one_body).all() and len(np.unique(copies[:, 0])) > 2  # whole bodies, several slices
    sim.step((0.0, 0.0))
    a = sim.agents()
    near = np.flatnonzero(np.hypot(*(a["xy"] - sim.robot_pose[:2, 3]).T) < 5.0)
    seen = set(np.unique(sim.last_sweep.instance[sim.last_labels == Label.DYNAMIC]).tolist())
    assert len(near) >= 3 and len(seen & set(near.tolist())) >= 0.7 * len(near)


def test_nobody_starts_on_the_robot():
    # seed 168 once put a follower whose slot fell in a wall back on top of the robot: a collision at t = 0
    # that every navigation predictor inherited
    sim = Simulation(seed=168, crowd="HIGH", session_index=1, drive="xy", inattentive=0.25)
    a = sim.agents()
    gaps = np.linalg.norm(a["xy"] - sim.robot_pose[:2, 3], axis=1) - a["radius"] - ROBOT_RADIUS
    assert gaps.min() > 1.0


def test_inattentive_people_are_logged_and_older_logs_still_resume(tmp_path):
    # sogm nav's crowds have people who ignore the robot; a log can have them too, so that a network is
    # trained on people walking into the robot as it will meet them
    log = simulate(tmp_path / "log", sessions=2, frames=2, seed=3, crowd="HIGH", progress=False, inattentive=0.5)
    assert log.session("s01_run").meta["simulator"]["inattentive"] == 0.5
    sim = Simulation(seed=3, crowd="HIGH", session_index=1, autopilot=True, inattentive=0.5)
    assert 0 < sim.crowd.inattentive.sum() < sim.n_people
    with pytest.raises(SogmError, match="inattentive"):
        simulate(tmp_path / "bad", sessions=1, frames=1, progress=False, inattentive=1.5)
    # a log written before the option (no key in its meta) had nobody inattentive: a rerun skips its sessions
    old = simulate(tmp_path / "old", sessions=2, frames=2, seed=3, progress=False)
    for s in old.sessions():
        meta = json.loads((s.root / "meta.json").read_text())
        del meta["simulator"]["inattentive"]
        (s.root / "meta.json").write_text(json.dumps(meta))
    frame = old.session("s01_run").frame_path(0)
    before = frame.stat().st_mtime_ns
    simulate(tmp_path / "old", sessions=2, frames=2, seed=3, progress=False)
    assert frame.stat().st_mtime_ns == before
    with pytest.raises(SogmError, match="other arguments"):
        simulate(tmp_path / "old", sessions=2, frames=2, seed=3, progress=False, inattentive=0.5)


def test_a_street_with_parked_and_moving_cars():
    """The street layout: the recording car drives its own lane; other cars drive theirs at 4-11 m/s, never
    nearer than GAP behind the car ahead; parked cars are movable, half of them gone the next session; a snapshot
    restores the traffic exactly."""
    from sogm.simulator.traffic import GAP

    sim = Simulation(seed=4, preset="hdl64", crowd="NONE", session_index=1, autopilot=True, duration=6.0,
                     layout="street")
    traffic, lanes = sim.traffic, sim.base_world._cache["traffic"]["lanes"]
    assert traffic.n >= 3 and len(lanes) == 4
    start = sim.robot_pose[:2, 3]
    assert abs(start[1] - lanes[0][0][1]) < 1e-6  # on the first lane, which no other car drives
    snap = sim.snapshot()
    moves = []
    for _ in range(10):
        before = traffic.at(np.array([1.0]))[0][0]
        sim.step(render=False)
        after = traffic.at(np.array([1.0]))[0][0]
        moves.append(np.linalg.norm(after - before, axis=1))
        for k in np.unique(traffic.lane):
            s = np.sort(traffic.s[traffic.lane == k] % traffic.length[k])
            if len(s) > 1:
                assert np.diff(np.append(s, s[0] + traffic.length[k])).min() >= GAP - 1.2  # 1.1 m/step at most
    step = np.concatenate(moves)
    step = step[step < 5.0]  # not the cars that came back to their lane's start
    assert step.max() <= 11.0 * 0.1 + 1e-6 and np.median(step) > 0.3
    end = sim.snapshot()
    sim.restore(snap)
    for _ in range(10):
        sim.step(render=False)
    assert np.array_equal(sim.traffic.s, end["traffic"]["s"])
    parked = [{t.uid for t in Simulation(seed=4, preset="hdl64", crowd="NONE", session_index=i, layout="street")
               .world.things if t.name == "car"} for i in (0, 1)]
    assert len(parked[0]) > 10 and 0.2 < len(parked[0] & parked[1]) / len(parked[0]) < 0.8
