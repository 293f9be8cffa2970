"""Levelling estimated poses on the floor each sweep sees (sogm.annotate.level)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from sogm.annotate.level import floor_plane, level_poses


def scene(rng) -> tuple[np.ndarray, np.ndarray]:
    """World points: a floor at z = 0 (8 cm grid), two walls, a box; 12 x 12 m. And the floor alone."""
    g = np.arange(-6, 6, 0.08)
    fx, fy = np.meshgrid(g, g)
    floor = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
    h = np.arange(0, 2.5, 0.08)
    wy, wz = np.meshgrid(g, h)
    walls = [np.column_stack([np.full(wy.size, x0), wy.ravel(), wz.ravel()]) for x0 in (-6.0, 6.0)]
    box = rng.uniform([1, 1, 0], [2, 2, 0.8], (2000, 3))
    return np.vstack([floor, *walls, box]), floor


def pose(x, y, yaw, roll=0.0, pitch=0.0, z=0.7) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def test_levelling_puts_every_sweeps_floor_flat_at_one_height_and_keeps_x_y_yaw():
    rng = np.random.default_rng(0)
    world, floor = scene(rng)
    n = 8
    true = np.stack([pose(0.3 * i, 0.1 * i, 0.2 * i, roll=np.radians(2.0)) for i in range(n)])  # a tilted mount
    frames = [(world - T[:3, 3]) @ T[:3, :3] for T in true]  # each sweep in its sensor frame
    frames = [f[np.linalg.norm(f, axis=1) < 8] for f in frames]
    # odometry with a degree of roll / pitch error and centimetres of height error per frame
    err = [pose(0, 0, 0, *np.radians(rng.uniform(-1.5, 1.5, 2)), z=rng.uniform(-0.05, 0.05)) for _ in range(n)]
    est = np.stack([e @ T for e, T in zip(err, true)])
    planes = [floor_plane(f) for f in frames]
    planes[3] = None  # a sweep that saw no floor takes its neighbour's correction
    out, h, n_floor = level_poses(est, planes, floor_height=0.0)
    assert h == 0.0 and n_floor == n - 1
    for i in range(n):
        seen = (floor - true[i, :3, 3]) @ true[i, :3, :3]  # the floor in sweep i's sensor frame
        w = seen[np.linalg.norm(seen, axis=1) < 8] @ out[i, :3, :3].T + out[i, :3, 3]
        if i != 3:
            assert np.abs(w[:, 2]).max() < 0.005  # flat at the floor height, 8 m away too
        up_error = np.degrees(np.arccos(np.clip(out[i, 2, :3] @ true[i, 2, :3], -1, 1)))
        assert up_error < (0.05 if i != 3 else 3.5)  # the true roll and pitch, mount tilt included
        np.testing.assert_allclose(out[i, :2, 3], est[i, :2, 3])  # x, y untouched
        yaw = lambda T: np.arctan2(T[1, 0], T[0, 0])  # noqa: E731
        assert abs(yaw(out[i]) - yaw(est[i])) < np.radians(0.1)
    # without a given height the floor stays about where the odometry put it
    assert abs(level_poses(est, planes)[1] - 0.0) < 0.06
    # no floor anywhere: the poses are left as they were
    same, _, none = level_poses(est, [None] * n)
    assert none == 0 and np.array_equal(same, est)


def test_floor_plane_refuses_clouds_without_a_floor():
    rng = np.random.default_rng(1)
    assert floor_plane(rng.uniform(-5, 5, (100, 3))) is None  # too few points
    wall = np.column_stack([np.full(5000, 3.0), rng.uniform(-3, 3, 5000), rng.uniform(-1, 2, 5000)])
    assert floor_plane(wall) is None  # a vertical plane is no floor


def test_alignment_finds_a_run_that_starts_beside_the_map_path():
    """A run that starts 2.5 m beside every place the mapping session went, turned, is still put where it
    belongs: candidate places cover the neighbourhood of the path, not only the path itself (which failed here)."""
    from sogm.annotate.align import align_to_map

    rng = np.random.default_rng(1)
    segments = [((0, 0), (30, 0)), ((30, 0), (30, 16)), ((30, 16), (0, 16)), ((0, 16), (0, 0))]  # a 30 x 16 m hall
    for _ in range(14):  # with wall stubs and furniture scattered in it
        c, a, length = rng.uniform([2, 2], [28, 14]), rng.uniform(0, np.pi), rng.uniform(0.5, 3)
        segments.append((c, c + length * np.array([np.cos(a), np.sin(a)])))
    walls = []
    for p0, p1 in segments:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        t = rng.uniform(0, 1, int(400 * np.linalg.norm(p1 - p0)))
        walls.append(np.c_[p0 + t[:, None] * (p1 - p0), rng.uniform(0, 2, len(t))])
    world = np.concatenate(walls)
    world += rng.normal(0, 0.01, world.shape)
    path = np.c_[np.linspace(5, 25, 40), np.full(40, 8.0), np.full(40, 0.6)]  # the map session's trajectory
    start = np.array([rng.uniform(8, 22), 10.5, 0.6])
    yaw = rng.uniform(0, 2 * np.pi)
    T_true = np.eye(4)  # the run's odometry frame (its start at the origin) -> world
    T_true[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T_true[:3, 3] = start
    seen = world[np.linalg.norm(world[:, :2] - start[:2], axis=1) < 5]
    source = (seen - T_true[:3, 3]) @ T_true[:3, :3]
    T, fitness = align_to_map(source, np.zeros(3), world, path)
    err = np.linalg.norm(source @ T[:3, :3].T + T[:3, 3] - seen, axis=1)
    assert fitness > 0.9 and np.percentile(err, 95) < 0.05


def lidar_in_box(height, lo, hi, ceiling=3.0, elevations_deg=np.arange(-15, 16, 2.0), columns=900):
    """A spinning lidar's returns (its sensor frame) at `height` over the floor of a box room whose walls stand at
    x = lo[0], hi[0] and y = lo[1], hi[1] around it."""
    el = np.radians(np.asarray(elevations_deg, float))[:, None]
    az = np.linspace(0, 2 * np.pi, columns, endpoint=False)[None]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.stack([np.where(d[:, k] > 0, hi[k] / d[:, k], lo[k] / d[:, k]) for k in (0, 1)]
                     + [np.where(d[:, 2] < 0, -height / d[:, 2], (ceiling - height) / d[:, 2])], 1)
    return d * np.nanmin(np.where(t > 0, t, np.inf), axis=1)[:, None]


def test_floor_plane_of_a_high_narrow_lidar_that_sees_the_floor_only_far_ahead():
    # a VLP-16 (+-15 deg) at 1.2 m near the end of a 2.5 m wide corridor: its lowest rings land on the floor
    # 4.5-5.2 m away and only ahead, where walls fill the window; two low boxes lie in the lowest slab
    rng = np.random.default_rng(0)
    p = lidar_in_box(1.2, lo=(-1.0, -2.0), hi=(1.5, 12.0))
    p = p + rng.normal(0, 0.01, p.shape)
    boxes = [np.column_stack([rng.uniform(x - 0.3, x + 0.3, 40), rng.uniform(y - 0.3, y + 0.3, 40),
                              np.full(40, z)]) for x, y, z in ((-0.8, -1.5, -1.05), (1.3, -1.8, -1.08))]
    p = np.vstack([p, *boxes])
    floor = np.abs(p[:, 2] + 1.2) < 0.03
    assert (floor & (np.hypot(p[:, 0], p[:, 1]) < 6)).mean() < 0.05  # the floor is under 5 % of the window
    n, d = floor_plane(p)
    assert np.degrees(np.arccos(n[2])) < 0.3 and abs(d - 1.2) < 0.02
