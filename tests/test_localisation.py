"""What the robot knows: its prior map from the annotation of a mapping session, lidar localisation against it, the
map kept up with what the lidar sees through, and episodes with each map and pose source. tests/test_nav.py tests
the navigation loop itself with the simulator's map and pose."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sogm.cli import main
from sogm.navigation import prior_map as prior_maps
from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator, run_episode
from sogm.navigation.localisation import compose, inverse, planar_matrix, planar_pose
from sogm.navigation.map_update import SeenThrough
from sogm.navigation.prior_map import PriorMap, fit_planar, prior_map
from sogm.navigation.simenv import NavSim
from sogm.simulator import Simulation
from sogm.tracking.perception import StaticMap

# a 24 x 16 m office; in its 15 s mapping session one person stands for 2.5 s, then walks 10 m
SEED, FRAMES = 0, 150


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("maps")


@pytest.fixture(scope="module")
def prior(cache) -> PriorMap:
    return prior_map(cache, SEED, "vlp32", FRAMES)  # ~30 s on 2 cores: simulate and annotate the mapping session


def _walls_seen(path_xy: np.ndarray, occupied: np.ndarray, origin: np.ndarray, reach: float = 20.0) -> np.ndarray:
    """(H, W) bool: the first occupied cell (0.1 m raster) along 720 rays from every 5th position of the path."""
    h, w = occupied.shape
    az = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    s = np.arange(0.05, reach, 0.05)
    seen = np.zeros_like(occupied)
    for p in path_xy[::5]:
        xy = p + np.stack([np.cos(az)[:, None] * s, np.sin(az)[:, None] * s], -1)
        ij = np.rint((xy - origin) / 0.1).astype(int)
        ij[..., 0], ij[..., 1] = ij[..., 0].clip(0, w - 1), ij[..., 1].clip(0, h - 1)
        hit = occupied[ij[..., 1], ij[..., 0]]
        first = np.argmax(hit, 1)
        ok = hit[np.arange(len(az)), first]
        seen[ij[ok, first[ok], 1], ij[ok, first[ok], 0]] = True
    return seen


def test_the_prior_map_has_the_walls_the_mapping_session_saw_and_not_its_people(prior):
    sim = Simulation(seed=SEED, session_index=0, crowd="NONE")  # the mapping day's world
    static, origin = sim.world.occupancy(0.1)
    permanent, _ = sim.base_world.occupancy(0.1)
    walls = _walls_seen(prior.truth["robot_xy"], static, origin) & permanent
    grid, grid_origin = sim.occupancy_grid(0.12)
    robot_map = prior.static_map(grid_origin, grid.shape, 0.12, 0.15, 1.9)
    rows, cols = np.nonzero(walls)
    distance = robot_map.distance(origin + 0.1 * np.stack([cols, rows], 1))
    assert len(rows) > 500 and (distance <= 0.121).mean() >= 0.9  # the wall cells seen, within one map cell
    # nothing on the paths people walked, away from the furniture and walls they passed
    band = (prior.height > 0.15) & (prior.height < 1.9)
    xy = prior.points[band, :2]
    people = prior.truth["people_xy"].reshape(-1, 2)
    assert prior.meta["people"] >= 1 and len(people) > 100
    near_person, _ = cKDTree(people).query(xy)
    on_paths = (near_person < prior.truth["people_radius"].max() + 0.1) & (sim.world.clearance(xy) > 0.3)
    assert on_paths.sum() <= 5 and band.sum() > 10_000
    assert prior.meta["annotate_s"] > 0 and abs(prior.meta["trajectory_error_mean_m"]) < 0.1


def test_the_map_frame_fit_undoes_a_rigid_motion():
    rng = np.random.default_rng(0)
    true = np.column_stack([rng.uniform(-5, 5, (50, 2)), np.full(50, 0.6)])
    moved = np.array([1.5, -2.0, 0.4])  # x, y, yaw of the estimate's frame in the world
    estimated = np.column_stack([(true[:, :2] - moved[:2]) @ planar_matrix(moved, 0)[:2, :2], true[:, 2] - 0.6])
    T = fit_planar(estimated, true)
    assert np.allclose(estimated @ T[:3, :3].T + T[:3, 3], true, atol=1e-9)
    assert np.allclose(planar_pose(T), moved)
    a, b = np.array([1.0, 2.0, 0.5]), np.array([-0.3, 0.8, -1.2])
    assert np.allclose(compose(compose(a, b), inverse(b)), a)


def test_a_world_s_prior_map_is_built_once_however_many_ask(tmp_path, monkeypatch):
    built = []

    def slow_build(seed, preset, frames, workdir):
        built.append(seed)
        time.sleep(0.5)
        meta = {"version": prior_maps.PRIOR_MAP_VERSION}
        return PriorMap(np.zeros((3, 3), np.float32), np.zeros(3, np.float32), meta)

    monkeypatch.setattr(prior_maps, "build_prior_map", slow_build)
    (tmp_path / ".mapping-vlp32_00007_100-x1y2").mkdir()  # a builder killed outright left its mapping log
    maps = []
    threads = [threading.Thread(target=lambda: maps.append(prior_map(tmp_path, 7, "vlp32", 100))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert built == [7] and len(maps) == 3  # the others waited for the first one's map, and read it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vlp32_00007_100.lock", "vlp32_00007_100.npz"]
    assert prior_map(tmp_path, 8, "vlp32", 100) is not None and built == [7, 8]  # another world, another map


def _wall_returns(y: np.ndarray, z: np.ndarray, x: float = 2.46) -> np.ndarray:
    """Sensor-frame returns from a wall across x m, at the world heights z (the sensor 0.6 m above the floor)."""
    yy, zz = np.meshgrid(y, z)
    return np.column_stack([np.full(yy.size, x), yy.ravel(), zz.ravel() - 0.6])


def test_the_lidar_clears_furniture_that_has_gone_and_keeps_what_it_sees_under_and_over():
    cells = np.arange(3) * 0.12 + 1.2  # x of three map columns
    cabinet = [(x, y, z) for x in cells for y in (-0.24, -0.12, 0.0, 0.12) for z in np.arange(0.2, 1.6, 0.05)]
    table = [(x, y, 0.72) for x in cells for y in (-0.96, -0.84, -0.72, -0.6)]  # a table top that still stands
    wall = [(x, y, z) for x in (2.4, 2.52) for y in np.arange(-1.2, 1.2, 0.1) for z in np.arange(0.1, 2.4, 0.1)]
    points = np.array(cabinet + table + wall, np.float32)
    prior = PriorMap(points, points[:, 2].copy())
    origin, shape = np.array([-6.0, -6.0]), (100, 100)
    m = prior.static_map(origin, shape, 0.12, 0.15, 1.9)
    clear = SeenThrough(m, prior.movable_voxels(m, 0.15, 1.9), 0.15, 1.9, stride=1, every=1)
    # the lidar sees a wall 4 m away through where the cabinet stood and through the wall (as through a window,
    # or a wall the map placed a little off), and under and over the table top
    sweep = np.vstack([_wall_returns(np.arange(-0.9, 0.6, 0.03), np.arange(0.2, 1.6, 0.05), 4.0),
                       _wall_returns(np.arange(-3.1, -1.75, 0.03), np.r_[np.arange(0.2, 0.6, 0.05), 1.2, 1.4], 4.0)])
    T = planar_matrix(np.zeros(3), 0.6)
    before = m.occupied.copy()
    for k in range(3):
        assert clear.update(sweep, T) == (k == 2)  # seen free in 3 sweeps
    gone = before & ~m.occupied
    assert gone.sum() == 12 and gone[48:52, 60:63].all()  # the cabinet's 4 x 3 cells
    assert m.occupied[42:46, 60:63].all() and m.occupied[40:60, 70:72].all()  # the table and the wall stay
    assert clear.cleared == 12


def test_a_goal_inside_furniture_that_has_gone_is_still_set_off_for():
    env = NavSim(SEED, "LOW")
    occ = env.true_map.occupied.copy()
    goal = np.rint((env.goal - env.true_map.origin) / env.true_map.resolution).astype(int)
    occ[goal[1] - 4:goal[1] + 5, goal[0] - 4:goal[0] + 5] = True  # the mapping day's cabinet where the goal is
    occ[goal[1], goal[0]] = False
    env.use_map(StaticMap(occ, env.true_map.origin, env.true_map.resolution), np.zeros((*occ.shape, 35), bool))
    nav = Navigator(env, "nopreds", NavConfig(map_source="annotation", pose_source="true"))
    here = np.rint((env.xy - env.true_map.origin) / env.true_map.resolution).astype(int)
    assert np.isfinite(nav.global_ctg[here[1], here[0]]) and nav.clearing is not None
    # the simulator's map has a way: its cost-to-go is the plain one, and nothing clears it
    exact = Navigator(NavSim(SEED, "LOW"), "nopreds", NavConfig(map_source="true", pose_source="true"))
    assert np.isinf(exact.global_ctg[exact.env.true_blocked]).sum() > 0 and exact.clearing is None


def test_lidar_localisation_stays_within_20_cm_and_3_degrees_and_runs_alike_twice(cache, prior):
    cfg = NavConfig(time_limit=8.0, mapping_frames=FRAMES)
    r = run_episode(SEED, "LOW", "nopreds", cfg, map_cache=cache)
    assert (r.map_source, r.pose_source) == ("annotation", "lidar")
    assert r.path_length > 3.0  # it drove
    assert r.position_error_max < 0.2 and r.yaw_error_max < 3.0 and r.position_error_mean < 0.1
    assert 0 < r.localisation_ms < 100 and r.map_fixes > 50
    # the same episode again gives the same results to the last digit, all but the wall and CPU times
    again = run_episode(SEED, "LOW", "nopreds", cfg, map_cache=cache)
    untimed = {"plan_ms": 0.0, "localisation_ms": 0.0, "localisation_ms_max": 0.0}
    assert replace(again, **untimed) == replace(r, **untimed)


@pytest.mark.parametrize("map_source, pose_source", [("annotation", "lidar"), ("annotation", "true"),
                                                     ("true", "lidar"), ("true", "true")])
def test_an_episode_runs_with_each_map_and_pose_source(cache, prior, tmp_path, map_source, pose_source):
    out = tmp_path / "o"
    args = ["nav", "--episodes", "1", "--seed", str(SEED), "--crowd", "LOW", "--predictor", "linsogm",
            "--time-limit", "2", "--map-source", map_source, "--pose-source", pose_source,
            "--set", f"mapping_frames={FRAMES}", "--map-cache", str(cache), "--trace", "--out", str(out)]
    assert main(args) == 0
    ep = json.loads((out / "linsogm" / f"{SEED:04d}_LOW.json").read_text())
    assert (ep["map_source"], ep["pose_source"]) == (map_source, pose_source) and ep["replans"] == 10
    lidar = pose_source == "lidar"
    assert (ep["localisation_ms"] > 0) == lidar and (ep["position_error_max"] > 0) == lidar
    assert ep["position_error_max"] < 0.2 and ep["yaw_error_max"] < 3.0
    with np.load(out / "linsogm" / f"{SEED:04d}_LOW.trace.npz") as tr:
        assert tr["believed_xy"].shape == tr["robot_xy"].shape == (20, 2)
        assert np.array_equal(tr["map_occupied"], tr["true_map_occupied"]) == (map_source == "true")
    assert f"| {map_source}, {pose_source} |" in (out / "table.md").read_text()
    assert not (out / "maps").exists()  # the maps came from --map-cache


@pytest.mark.parametrize("bad, named", [(["--set", "map_source=bogus"], "map_source"),
                                        (["--set", "pose_source=bogus"], "pose_source"),
                                        (["--set", "mapping_frames=3"], "mapping_frames"),
                                        (["--set", "localisation.map_every=0"], "localisation.map_every")])
def test_a_bogus_source_is_refused_before_anything_is_written(tmp_path, capsys, bad, named):
    out = tmp_path / "o"
    assert main(["nav", "--episodes", "1", "--crowd", "LOW", "--out", str(out)] + bad) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sogm nav: error:") and named in err
    with pytest.raises(SystemExit) as stop:  # the flag's choices are argparse's: exit 2, usage on stderr
        main(["nav", "--episodes", "1", "--out", str(out), "--map-source", "bogus"])
    assert stop.value.code == 2 and not out.exists()
