"""The robot: a smooth, collision-free tour through the world, time-parametrised, plus unicycle kinematics."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from sogm.datasets.simulator.navgrid import NavGrid
from sogm.errors import SogmError

ROBOT_RADIUS = 0.3  # m, footprint used for collisions
MIN_SPEED, MAX_SPEED = 0.5, 1.2


def poses_from_xy_yaw(xy: np.ndarray, yaw: np.ndarray, z: float, roll: np.ndarray | None = None,
                      pitch: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) positions, (N,) yaw (and optional small roll, pitch) -> (N, 4, 4) T_world_sensor at height z.

    Rotation = Rz(yaw) @ Ry(pitch) @ Rx(roll).
    """
    n = len(xy)
    T = np.zeros((n, 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    if roll is None and pitch is None:
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = 1.0
    else:
        cr, sr = np.cos(roll), np.sin(roll)
        cp, sp = np.cos(pitch), np.sin(pitch)
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = c * cp, c * sp * sr - s * cr, c * sp * cr + s * sr
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = s * cp, s * sp * sr + c * cr, s * sp * cr - c * sr
        T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sp, cp * sr, cp * cr
    T[:, 3, 3] = 1.0
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return T


class Vibration:
    """Small roll and pitch of the sensor mast (floor unevenness, wheel bumps): a few sines per axis,
    seeded, a pure function of time so that every pose query agrees. rms ~ `rms_deg` per axis."""

    def __init__(self, rng: np.random.Generator, rms_deg: float = 0.15):
        self.freq = rng.uniform(0.7, 6.0, (2, 3))
        self.phase = rng.uniform(0, 2 * np.pi, (2, 3))
        self.amp = np.deg2rad(rms_deg) * np.sqrt(2.0 / 3.0) * rng.uniform(0.7, 1.3, (2, 3))

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Roll and pitch (rad) at session times t (N,)."""
        w = np.sin(2 * np.pi * self.freq[:, :, None] * np.asarray(t, float)[None, None] + self.phase[:, :, None])
        ang = (self.amp[:, :, None] * w).sum(1)
        return ang[0], ang[1]


class Trajectory:
    """Positions and headings sampled densely in time; `at(t)` interpolates (t clamped to the ends)."""

    def __init__(self, t: np.ndarray, xy: np.ndarray, yaw: np.ndarray):
        self.t, self.xy, self.yaw = t, xy, np.unwrap(yaw)

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, float), self.t[0], self.t[-1])
        xy = np.stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])], -1)
        return xy, np.interp(t, self.t, self.yaw)

    def velocity(self, t: float, dt: float = 0.05) -> np.ndarray:
        a, _ = self.at(np.array([t - dt / 2, t + dt / 2]))
        return (a[1] - a[0]) / dt

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def _smooth_path(world, raw: np.ndarray, radius: float) -> np.ndarray:
    """Resample at 5 cm and smooth; points that would come too close to obstacles stay on the raw path."""
    seg = np.hypot(*np.diff(raw, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    ss = np.arange(0, s[-1], 0.05)
    p = np.stack([np.interp(ss, s, raw[:, 0]), np.interp(ss, s, raw[:, 1])], -1)
    out, assigned = p.copy(), np.zeros(len(p), bool)
    for sigma in (16.0, 8.0, 4.0, 2.0):  # 0.8 m ... 0.1 m of smoothing, the most that stays clear
        q = gaussian_filter1d(p, sigma, axis=0, mode="nearest")
        take = (world.clearance(q) > radius + 0.08) & ~assigned
        out[take] = q[take]
        assigned |= take
    p = out
    p = gaussian_filter1d(p, 1.5, axis=0, mode="nearest")
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    ss = np.arange(0, s[-1], 0.05)
    return np.stack([np.interp(ss, s, p[:, 0]), np.interp(ss, s, p[:, 1])], -1)


def plan_tour(world, rng: np.random.Generator, length: float, start: np.ndarray | None = None,
              radius: float = ROBOT_RADIUS) -> Trajectory:
    """A smooth tour of at least `length` metres through random waypoints, at 0.5-1.2 m/s.

    Paths are planned on a 0.1 m grid inflated by radius + 0.2 m, with a cost that keeps away from walls,
    then smoothed; the speed drops in curves and ramps up and down smoothly.
    """
    nav = NavGrid(world, inflate=radius + 0.2, resolution=0.1, wall_penalty=3.0)
    if not nav.free.any():
        raise SogmError("world has no room for the robot")
    cells = np.flatnonzero(nav.free.ravel())
    if start is None:
        start = nav.xy(np.array([int(rng.integers(len(cells)))]))[0]
    start = nav.xy(nav.nearest_node(np.atleast_2d(start)))[0]  # on the planning grid's free space
    pts = [np.atleast_2d(start)]
    total, heading = 0.0, None
    for _ in range(40):
        if total >= length:
            break
        dist, pred = nav.reachable_from(pts[-1][-1])
        s_node = nav.nearest_node(pts[-1][-1:])[0]
        ok = np.flatnonzero(np.isfinite(dist) & (dist > 6.0) & (dist < 30.0))
        if len(ok) == 0:
            ok = np.flatnonzero(np.isfinite(dist) & (dist > 1.0))
        if len(ok) == 0:
            raise SogmError("robot cannot move: no reachable waypoint")
        best = None
        for _ in range(8):  # avoid U-turns where possible
            g = int(rng.choice(ok))
            path = nav.trace(pred, int(s_node), g)
            if heading is None or len(path) < 12:
                best = path
                break
            d = path[min(12, len(path) - 1)] - path[0]
            if np.dot(d, heading) > 0.2 * np.hypot(*d):
                best = path
                break
            best = path if best is None else best
        path = best
        heading = path[-1] - path[-min(12, len(path))]
        pts.append(path[1:])
        total += float(np.hypot(*np.diff(path, axis=0).T).sum())
    raw = np.concatenate(pts)
    raw = raw[np.concatenate([[True], np.hypot(*np.diff(raw, axis=0).T) > 1e-6])]
    p = _smooth_path(world, raw, radius)
    tangent = np.gradient(p, axis=0)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = gaussian_filter1d(yaw, 3.0, mode="nearest")
    curvature = np.abs(np.gradient(yaw)) / 0.05
    v_nom = rng.uniform(0.8, 1.1)
    v = np.clip(v_nom / (1.0 + 0.8 * gaussian_filter1d(curvature, 10.0, mode="nearest")), MIN_SPEED, MAX_SPEED)
    v = gaussian_filter1d(v, 20.0, mode="nearest")
    # start and stop smoothly (accelerate from MIN_SPEED over the first metre: the log starts mid-motion)
    t = np.concatenate([[0.0], np.cumsum(0.05 / (0.5 * (v[1:] + v[:-1])))])
    return Trajectory(t, p, yaw)


def integrate_twist(xy: np.ndarray, yaw: float, v: float, omega: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unicycle motion at constant (v, omega) for times t (N,) from (xy, yaw): exact arcs."""
    t = np.asarray(t, float)
    th = yaw + omega * t
    if abs(omega) < 1e-9:
        d = v * t
        return xy + np.stack([d * np.cos(yaw), d * np.sin(yaw)], -1), th
    r = v / omega
    return xy + np.stack([r * (np.sin(th) - np.sin(yaw)), -r * (np.cos(th) - np.cos(yaw))], -1), th
