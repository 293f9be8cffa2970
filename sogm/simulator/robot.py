"""The robot: a smooth, collision-free tour through the world, time-parametrised, plus unicycle kinematics."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.ndimage import gaussian_filter1d

from sogm.core.errors import SogmError
from sogm.simulator.navgrid import NavGrid

ROBOT_RADIUS = 0.3  # m, footprint used for collisions
MIN_SPEED, MAX_SPEED = 0.5, 1.2  # cruising; slower only in tight corners and turn-arounds
MAX_YAW_RATE = 1.3  # rad/s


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


def _resample(p: np.ndarray, step: float = 0.05) -> np.ndarray:
    """Points every `step` m along a polyline, both ends kept."""
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / step)), 1)
    ss = np.linspace(0, s[-1], n + 1)
    return np.stack([np.interp(ss, s, p[:, 0]), np.interp(ss, s, p[:, 1])], -1)


def _smooth_ends_fixed(p: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing that keeps both end points (odd reflection about them)."""
    n = min(int(4 * sigma) + 1, len(p) - 1)
    if n < 1:
        return p.copy()
    ext = np.concatenate([2 * p[0] - p[n:0:-1], p, 2 * p[-1] - p[-2:-n - 2:-1]])
    return gaussian_filter1d(ext, sigma, axis=0, mode="nearest")[n:n + len(p)]


def _smooth_path(world, raw: np.ndarray, radius: float) -> np.ndarray:
    """Resample at 5 cm and smooth; points that would come too close to obstacles stay on the raw path."""
    p = _resample(raw)
    out, assigned = p.copy(), np.zeros(len(p), bool)
    for sigma in (16.0, 8.0, 4.0, 2.0):  # 0.8 m ... 0.1 m of smoothing, the most that stays clear
        q = _smooth_ends_fixed(p, sigma)
        take = (world.clearance(q) > radius + 0.08) & ~assigned
        out[take] = q[take]
        assigned |= take
    return _resample(_smooth_ends_fixed(out, 1.5))


def _length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum())


def _end_direction(path: np.ndarray, span: int = 12) -> np.ndarray:
    d = path[-1] - path[-min(span, len(path))]
    return d / max(np.hypot(*d), 1e-9)


def _next_segment(nav: NavGrid, rng: np.random.Generator, here: np.ndarray, heading: np.ndarray | None,
                  tries: int = 24) -> np.ndarray | None:
    """A shortest path from `here` to a random waypoint 6-30 m away that does not turn back on `heading`
    (its first metre within ~100 deg of it); None when every candidate turns back."""
    dist, pred = nav.reachable_from(here)
    s_node = int(nav.nearest_node(np.atleast_2d(here))[0])
    ok = np.flatnonzero(np.isfinite(dist) & (dist > 6.0) & (dist < 30.0))
    if len(ok) == 0:
        ok = np.flatnonzero(np.isfinite(dist) & (dist > 1.0))
    if len(ok) == 0:
        return None
    best, best_cos = None, -2.0
    for _ in range(tries):
        path = nav.trace(pred, s_node, int(rng.choice(ok)))
        if heading is None:
            return path
        d = path[min(10, len(path) - 1)] - path[0]
        cos = float(np.dot(d, heading) / max(np.hypot(*d), 1e-9))
        if cos > 0.3:
            return path
        if cos > best_cos:
            best, best_cos = path, cos
    return best if best_cos > -0.2 else None


def plan_tour(world, rng: np.random.Generator, length: float, start: np.ndarray | None = None,
              radius: float = ROBOT_RADIUS) -> Trajectory:
    """A smooth tour of at least `length` metres through random waypoints, cruising at 0.5-1.2 m/s.

    Paths are planned on a 0.1 m grid inflated by radius + 0.2 m, with a cost that keeps away from walls,
    then smoothed; the speed drops in curves. Waypoints are chosen so that the robot does not turn back;
    where it must (a dead end), it slows to a stop, turns on the spot at <= 0.8 rad/s and drives on.
    """
    nav = NavGrid(world, inflate=radius + 0.2, resolution=0.1, wall_penalty=3.0)
    if not nav.free.any():
        raise SogmError("world has no room for the robot")
    cells = np.flatnonzero(nav.free.ravel())
    if start is None:
        start = nav.xy(np.array([int(rng.integers(len(cells)))]))[0]
    start = nav.xy(nav.nearest_node(np.atleast_2d(start)))[0]  # on the planning grid's free space
    pieces: list[list[np.ndarray]] = [[np.atleast_2d(start)]]  # runs of path between turn-arounds
    total = 0.0
    for _ in range(200):
        if total >= length:
            break
        here = pieces[-1][-1][-1]
        run = np.concatenate(pieces[-1])
        heading = _end_direction(run) if len(run) > 1 else None
        path = _next_segment(nav, rng, here, heading)
        if path is None:  # every way on turns back (a dead end): turn on the spot here
            path = _next_segment(nav, rng, here, None)
            if path is None:
                raise SogmError("robot cannot move: no reachable waypoint")
            pieces.append([path[:1]])
        pieces[-1].append(path[1:])
        total += _length(path)
    t_all, xy_all, yaw_all = [], [], []
    v_nom = rng.uniform(0.8, 1.1)
    t0 = 0.0
    for k, piece in enumerate(pieces):
        raw = np.concatenate(piece)
        raw = raw[np.concatenate([[True], np.hypot(*np.diff(raw, axis=0).T) > 1e-6])]
        if len(raw) < 3:
            continue
        t, p, yaw = _timed_path(world, raw, radius, v_nom, stop_start=k > 0, stop_end=k < len(pieces) - 1)
        if yaw_all:  # turn on the spot from the last heading to the new one (shortest way round)
            last = yaw_all[-1][-1]
            yaw = yaw + np.round((last - yaw[0]) / (2 * np.pi)) * 2 * np.pi
            turn = (yaw[0] - last + np.pi) % (2 * np.pi) - np.pi
            dur = max(abs(turn) / 0.8, 0.2)
            tt = np.arange(0.05, dur, 0.05)
            t_all.append(t0 + tt)
            xy_all.append(np.repeat(p[:1], len(tt), 0))
            yaw_all.append(last + turn * (1 - np.cos(np.pi * tt / dur)) / 2)  # smooth start and stop
            t0 += dur
            yaw = yaw - yaw[0] + last + turn
        t_all.append(t0 + t)
        xy_all.append(p)
        yaw_all.append(yaw)
        t0 += t[-1] + 0.05
    return Trajectory(np.concatenate(t_all), np.concatenate(xy_all), np.concatenate(yaw_all))


def _timed_path(world, raw: np.ndarray, radius: float, v_nom: float, stop_start: bool, stop_end: bool
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth a path and give it a speed profile: times (N,), xy (N, 2) every 5 cm, yaw (N,)."""
    p = _smooth_path(world, raw, radius)
    tangent = np.gradient(p, axis=0)
    yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = gaussian_filter1d(yaw, 3.0, mode="nearest")
    curvature = np.abs(np.gradient(yaw)) / max(_length(p) / max(len(p) - 1, 1), 1e-6)
    v = np.clip(v_nom / (1.0 + 0.8 * gaussian_filter1d(curvature, 10.0, mode="nearest")), MIN_SPEED, MAX_SPEED)
    # tight corners (doors): slower still, so that the turn rate stays <= MAX_YAW_RATE
    v = np.maximum(np.minimum(v, MAX_YAW_RATE / np.maximum(gaussian_filter1d(curvature, 2.0, mode="nearest"), 1e-6)),
                   0.2)
    v = ndimage.minimum_filter1d(v, 21, mode="nearest")  # hold the slow speed around the corner (+-0.5 m)
    v = gaussian_filter1d(v, 6.0, mode="nearest")  # and ease in and out of it
    # stopping for a turn on the spot: decelerate at 0.3 m/s^2 (v^2 = 2 a d), never below 0.1 m/s
    ds = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    if stop_end:
        v = np.minimum(v, np.sqrt(0.01 + 2 * 0.3 * (s[-1] - s)))
    if stop_start:
        v = np.minimum(v, np.sqrt(0.01 + 2 * 0.3 * s))
    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[1:] + v[:-1])))])
    return t, p, yaw


def integrate_twist(xy: np.ndarray, yaw: float, v: float, omega: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unicycle motion at constant (v, omega) for times t (N,) from (xy, yaw): exact arcs."""
    t = np.asarray(t, float)
    th = yaw + omega * t
    if abs(omega) < 1e-9:
        d = v * t
        return xy + np.stack([d * np.cos(yaw), d * np.sin(yaw)], -1), th
    r = v / omega
    return xy + np.stack([r * (np.sin(th) - np.sin(yaw)), -r * (np.cos(th) - np.cos(yaw))], -1), th
