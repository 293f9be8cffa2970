"""Moving cars on the lanes of a street layout (sogm.simulator.layouts._street).

Each lane carries a few cars, each at its own cruising speed (4-11 m/s) and never closer than GAP to the car
ahead; a car that reaches its lane's end comes back at the start, as if the street ran on beyond the scene.
Cars neither see people nor each other at the crossing: the scenes are for annotation (what moves and what stays
put, at a car's speed and size), not a traffic model. The first lane is the recording car's own (lane_drive), and
no other car drives in it. Cars are rendered like people: posed at every azimuth slice's time and cast as dynamic
returns, their instance ids after the people's.
"""

from __future__ import annotations

import numpy as np

import sogm.simulator.geometry as geometry
from sogm.simulator.furniture import car_parts
from sogm.simulator.robot import Trajectory

GAP = 8.0  # m between a car's centre and the one ahead (bumper to bumper about 3.5 m)
REACH = 2.5  # m: no part of a car is farther than this from its centre


class Traffic:
    """The cars of one session: lane, distance along it and speed per car, advanced by step(dt)."""

    def __init__(self, world, rng: np.random.Generator):
        lanes = world._cache["traffic"]["lanes"][1:]  # the first is the recording car's
        self.start = np.array([a for a, _ in lanes], float)  # (L, 2)
        d = np.array([b for _, b in lanes], float) - self.start
        self.length = np.hypot(d[:, 0], d[:, 1])
        self.dir = d / self.length[:, None]
        lane, s = [], []
        for k, length in enumerate(self.length):
            n = int(rng.integers(1, max(2, int(length // 25)) + 1))
            lane += [k] * n
            s += list(np.sort(rng.choice(np.arange(0.0, length - GAP, GAP), n, replace=False)))
        self.lane, self.s = np.array(lane, int), np.array(s, float)
        n = len(self.lane)
        self.cruise = rng.uniform(4.0, 11.0, n)
        self.speed = self.cruise.copy()
        self.dims = np.column_stack([rng.uniform(1.9, 2.4, n), rng.uniform(0.85, 0.95, n), rng.uniform(1.4, 1.7, n)])
        self.reflectivity = rng.uniform(0.1, 0.9, n).astype(np.float32)
        self.prev_s = self.s.copy()

    @property
    def n(self) -> int:
        return len(self.lane)

    def step(self, dt: float) -> None:
        """Advance by dt: each car at its cruising speed unless the one ahead in its lane is closer than GAP."""
        self.s = self.s % self.length[self.lane]
        self.prev_s = self.s.copy()
        ahead = np.full(self.n, np.inf)
        for k in np.unique(self.lane):
            cars = np.flatnonzero(self.lane == k)
            if len(cars) > 1:
                order = cars[np.argsort(self.s[cars])]
                gap = (np.roll(self.s[order], -1) - self.s[order]) % self.length[k]
                ahead[order] = gap
        self.speed = np.clip(np.minimum(self.cruise, (ahead - GAP) / 1.5), 0.0, None)
        self.s = self.s + self.speed * dt

    def at(self, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Car centres (S, K, 2) and headings (S, K) at fractions alpha (S,) of the last step (0: its start)."""
        s = self.prev_s[None] + alpha[:, None] * (self.s - self.prev_s)[None]
        s = s % self.length[self.lane][None]
        xy = self.start[self.lane][None] + s[..., None] * self.dir[self.lane][None]
        yaw = np.broadcast_to(np.arctan2(self.dir[self.lane, 1], self.dir[self.lane, 0]), s.shape)
        return xy, yaw

    def mesh(self, xy: np.ndarray, yaw: np.ndarray, who: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cars `who` (M,) at xy (M, 2), yaw (M,) -> vertices, triangles and the entry (0..M-1) of each triangle."""
        parts = [car_parts(x, y, a, *self.dims[c]) for (x, y), a, c in zip(xy, yaw, who)]
        flat = [p for ps in parts for p in ps]
        if not flat:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.int64)
        v, f = geometry.prisms(np.array([[p.x, p.y] for p in flat]), np.array([p.z0 for p in flat]),
                               np.array([p.z1 for p in flat]), np.array([[p.hx, p.hy] for p in flat]),
                               np.array([p.yaw for p in flat]), 4)
        per_part = len(f) // len(flat)
        entry = np.repeat(np.repeat(np.arange(len(parts)), [len(ps) for ps in parts]), per_part)
        return v, f, entry

    def snapshot(self) -> dict:
        return {"s": self.s.copy(), "prev_s": self.prev_s.copy(), "speed": self.speed.copy()}

    def restore(self, snap: dict) -> None:
        self.s, self.prev_s, self.speed = snap["s"].copy(), snap["prev_s"].copy(), snap["speed"].copy()


def lane_drive(world, rng: np.random.Generator, duration: float) -> Trajectory:
    """The recording car's drive along the street's first lane at a steady 5-9 m/s (slower where the session
    would run past the lane's end), from 3-6 m after its start; every session starts near the same place."""
    (a, b) = (np.array(p, float) for p in world._cache["traffic"]["lanes"][0])
    length = float(np.hypot(*(b - a)))
    direction = (b - a) / length
    start = float(rng.uniform(3.0, 6.0))
    speed = min(float(rng.uniform(5.0, 9.0)), (length - start - 5.0) / max(duration, 1e-6))
    t = np.linspace(0.0, duration, max(int(duration / 0.05), 2))
    xy = a + (start + speed * t)[:, None] * direction
    return Trajectory(t, xy, np.full(len(t), float(np.arctan2(direction[1], direction[0]))))
