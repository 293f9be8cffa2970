"""One simulated session, stepped one lidar sweep at a time (open loop or closed loop).

    sim = Simulation(seed=0, preset="vlp32", crowd="MEDIUM", session_index=1)
    frame = sim.step((0.8, 0.1))          # (v, omega) for drive="twist", (vx, vy) for drive="xy"
    sim.robot_pose, sim.agents(), sim.min_clearance(), sim.goal, sim.last_labels

With autopilot=True the robot follows a smooth planned tour (what `simulate` records); step() then
takes no command. Worlds, crowds and the lidar are the same classes in both cases.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import ndimage

from sogm.core.errors import SogmError
from sogm.data.log import Frame
from sogm.simulator.body import people_mesh
from sogm.simulator.crowd import Crowd, check_behaviour, crowd_density
from sogm.simulator.furniture import session_world
from sogm.simulator.layouts import permanent_world
from sogm.simulator.lidar import BAND, Lidar, PeopleBatch, Sweep, get_preset
from sogm.simulator.places import routines
from sogm.simulator.robot import ROBOT_RADIUS, Trajectory, Vibration, integrate_twist, plan_tour, poses_from_xy_yaw
from sogm.simulator.traffic import REACH, Traffic, lane_drive
from sogm.simulator.world import World

EPOCH = 1_750_000_000.0  # stamps look like a real recording's (float64 seconds)


@lru_cache(maxsize=4)
def _base_world(seed: int, layout: str | None) -> World:
    return permanent_world(seed, layout)


def session_stamp0(session_index: int) -> float:
    """First stamp of a session: sessions are recorded a day apart."""
    return EPOCH + 86400.0 * session_index


class Simulation:
    """A session's world, crowd, robot and lidar, advanced one sweep (1 / rate_hz seconds) per step.

    seed picks the world (layout, permanent structure, movables of session 0); session_index picks the
    session's movables, crowd and robot start (0 is the nearly empty mapping session). crowd: NONE, LOW,
    MEDIUM, HIGH (people per free floor area) or n_people. drive: "twist" steps take (v, omega),
    "xy" steps take a world velocity (vx, vy) and the heading follows the motion. autopilot=True plans a
    smooth tour of `duration` s from the robot's home and step() takes no command.

    State: robot_pose (4, 4) T_world_sensor, robot_velocity, time, stamp, goal (2,), done, agents(),
    min_clearance(), collides(), occupancy_grid(), world (static geometry: World.clearance etc.),
    last_sweep / last_labels, tracks(). snapshot()/restore() and future_people() for look-ahead.
    The robot is not stopped by walls or people: check collides() / min_clearance() after each step.
    People treat the robot as one more ORCA agent (radius ROBOT_RADIUS + 0.15 m), except a fraction
    `inattentive` of them, who ignore it (sogm.simulator.crowd). crowd_behaviour: "random" (goals drawn at random
    in each session's free space) or "intent" (the building's routines, the same in every session of a seed:
    sogm.simulator.intent).
    """

    def __init__(self, seed: int = 0, preset: str = "vlp32", crowd: str = "MEDIUM", session_index: int = 1,
                 drive: str = "twist", autopilot: bool = False, duration: float = 60.0,
                 n_people: int | None = None, layout: str | None = None, vibration_deg: float = 0.15,
                 inattentive: float = 0.0, crowd_behaviour: str = "random"):
        if drive not in ("twist", "xy"):
            raise SogmError(f"drive must be 'twist' or 'xy', got {drive!r}")
        if session_index < 0:
            raise SogmError(f"session_index must be >= 0, got {session_index}")
        self.seed, self.session_index, self.drive = int(seed), int(session_index), drive
        self.preset = get_preset(preset)
        self.crowd_level = str(crowd).upper()
        density = crowd_density(crowd)
        self.base_world = _base_world(self.seed, layout)
        self.world = session_world(self.base_world, self.seed, self.session_index)
        self.lidar = Lidar(self.preset, self.world)
        self.dt = self.preset.period
        self.autopilot, self.duration = autopilot, float(duration)
        self.vibration_deg = float(vibration_deg)
        self.inattentive = float(inattentive)
        self.crowd_behaviour = check_behaviour(crowd_behaviour)
        free_area = float(self.world.free_component(0.45)[0].sum()) * 0.01
        if n_people is None:
            rng = np.random.default_rng([self.seed, 0xBEE, self.session_index])
            if self.session_index == 0:  # the mapping session: few or no people
                n_people = int(rng.integers(0, 3)) if density > 0 else 0
            else:
                n_people = int(round(density * free_area / 100.0 * rng.uniform(0.8, 1.2)))
        self.n_people = int(n_people)
        self.reset()

    # ---- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the session's start: same robot start, goal and crowd (seeded)."""
        base = [self.seed, self.session_index]
        self._rng_lidar = np.random.default_rng(base + [1])
        self._vibration = Vibration(np.random.default_rng(base + [4]), self.vibration_deg)
        r, p = self._vibration(np.array([0.0]))
        self._tilt = (float(r[0]), float(p[0]))  # roll, pitch now
        rng_robot = np.random.default_rng(base + [2])
        rng_crowd = np.random.default_rng(base + [3])
        self.trajectory: Trajectory | None = None
        street = "traffic" in self.base_world._cache
        if self.autopilot and street:  # a car: it drives its lane
            self.trajectory = lane_drive(self.base_world, rng_robot, self.duration)
            xy, yaw = self.trajectory.at(np.array([0.0]))
            self._xy, self._yaw = xy[0], float(yaw[0])
        elif self.autopilot:
            # every session leaves from the robot's home (a dock), as a deployed robot does: sessions
            # overlap where they start, which is what aligning them to the map needs
            start = self.home + rng_robot.normal(0, 0.3, 2)
            if self.world.clearance(start[None])[0] < ROBOT_RADIUS + 0.3:
                start = self.home
            self.trajectory = plan_tour(self.world, rng_robot, length=self.duration * 1.2 + 5.0, start=start)
            xy, yaw = self.trajectory.at(np.array([0.0]))
            self._xy, self._yaw = xy[0], float(yaw[0])
        else:
            self._xy = self.world.sample_free(rng_robot, 1, inflate=ROBOT_RADIUS + 0.3)[0]
            self._yaw = float(rng_robot.uniform(-np.pi, np.pi))
        far = self.world.sample_free(rng_robot, 16, inflate=ROBOT_RADIUS + 0.3)
        self.goal = far[int(np.argmax(np.hypot(*(far - self._xy).T)))]
        self._vel = np.zeros(2)
        # part of the crowd starts and walks near where the robot will drive (its first 15 s)
        focus = self._xy[None] if self.trajectory is None else self.trajectory.at(np.arange(0.0, 15.0, 1.0))[0]
        self.crowd = Crowd(self.world, self.n_people, rng_crowd, self.dt, self._xy, ROBOT_RADIUS, focus=focus,
                           inattentive=self.inattentive,
                           routines=routines(self.base_world, self.seed) if self.crowd_behaviour == "intent" else None)
        # a street's moving cars (none indoors)
        self.traffic = Traffic(self.base_world, np.random.default_rng(base + [5])) if street else None
        self.stamp0 = session_stamp0(self.session_index)
        self.k = 0  # steps taken
        self.last_sweep: Sweep | None = None
        self.track_t, self.track_xy = [self.stamp0], [self.crowd.state.xy.copy()]
        self.track_vel = [self.crowd.state.vel.copy()]
        self.track_heading = [self.crowd.state.heading.copy()]

    @property
    def home(self) -> np.ndarray:
        """The robot's home in this world (same in every session): where autopilot tours start."""
        if not hasattr(self, "_home"):
            rng = np.random.default_rng([self.seed, 0x40E])
            # home is in the permanent world's free space, away from walls, so movables rarely block it
            base = self.base_world.sample_free(rng, 8, inflate=ROBOT_RADIUS + 0.8)
            ok = self.world.clearance(base) > ROBOT_RADIUS + 0.5
            self._home = base[int(np.argmax(ok))] if ok.any() else self.world.sample_free(rng, 1, ROBOT_RADIUS + 0.5)[0]
        return self._home

    @property
    def time(self) -> float:
        """Seconds since the session started."""
        return self.k * self.dt

    @property
    def stamp(self) -> float:
        return round(self.stamp0 + self.time, 6)

    @property
    def robot_pose(self) -> np.ndarray:
        """(4, 4) T_world_sensor now."""
        return poses_from_xy_yaw(self._xy[None], np.array([self._yaw]), self.preset.height,
                                 np.array([self._tilt[0]]), np.array([self._tilt[1]]))[0]

    @property
    def robot_velocity(self) -> np.ndarray:
        return self._vel.copy()

    @property
    def last_labels(self) -> np.ndarray | None:
        return None if self.last_sweep is None else self.last_sweep.labels

    def agents(self) -> dict[str, np.ndarray]:
        """People now: xy (A, 2), vel (A, 2), radius (A,), height (A,), heading (A,)."""
        st = self.crowd.state
        return {"xy": st.xy.copy(), "vel": st.vel.copy(), "radius": self.crowd.radius.copy(),
                "height": self.crowd.height.copy(), "heading": st.heading.copy()}

    def min_clearance(self, radius: float = ROBOT_RADIUS) -> float:
        """Smallest gap (m) between the robot disc and any obstacle or person; negative when colliding."""
        d = float(self.world.clearance(self._xy[None])[0]) - radius
        if self.n_people:
            st = self.crowd.state
            d = min(d, float(np.min(np.hypot(*(st.xy - self._xy).T) - self.crowd.radius)) - radius)
        return d

    def collides(self, radius: float = ROBOT_RADIUS) -> bool:
        return self.min_clearance(radius) < 0.0

    def occupancy_grid(self, resolution: float = 0.1, inflate: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Static obstacles of this session: (H, W) bool (row = y) and the xy of cell (0, 0)'s centre."""
        occ, origin = self.world.occupancy(0.1)
        if resolution != 0.1 or inflate > 0:
            dist = ndimage.distance_transform_edt(~occ) * 0.1
            H, W = occ.shape
            ys = origin[1] - 0.05 + resolution * (np.arange(int(np.ceil(H * 0.1 / resolution))) + 0.5)
            xs = origin[0] - 0.05 + resolution * (np.arange(int(np.ceil(W * 0.1 / resolution))) + 0.5)
            r = np.clip(np.round((ys - origin[1]) / 0.1).astype(int), 0, H - 1)
            c = np.clip(np.round((xs - origin[0]) / 0.1).astype(int), 0, W - 1)
            occ = dist[np.ix_(r, c)] <= inflate + 0.05
            origin = np.array([xs[0], ys[0]])
        return occ, origin

    # ---- stepping -------------------------------------------------------------------------
    def _motion(self, cmd) -> tuple[np.ndarray, np.ndarray]:
        """Robot xy (C+1, 2) and yaw (C+1,) at every column time of this step and at its end."""
        tau = np.append(self.lidar.col_time, self.dt)
        if self.trajectory is not None and cmd is None:
            return self.trajectory.at(self.time + tau)
        if cmd is None:
            raise SogmError("step() needs a velocity command unless autopilot=True")
        a, b = float(cmd[0]), float(cmd[1])
        if not (np.isfinite(a) and np.isfinite(b)):
            raise SogmError(f"velocity command must be finite, got {cmd!r}")
        if self.drive == "twist":
            return integrate_twist(self._xy, self._yaw, a, b, tau)
        xy = self._xy + tau[:, None] * np.array([a, b])
        yaw = np.full(len(tau), np.arctan2(b, a) if np.hypot(a, b) > 1e-3 else self._yaw)
        return xy, yaw

    def step(self, cmd=None, dt: float | None = None, render: bool = True) -> Frame | None:
        """Advance one sweep period; returns the sweep (a Frame in the sensor frame) recorded over it.

        cmd: (v, omega) for drive="twist" or world (vx, vy) for drive="xy"; None with autopilot.
        The step length is the lidar period (dt, if given, must equal it). render=False skips the lidar.
        """
        if dt is not None and abs(dt - self.dt) > 1e-9:
            raise SogmError(f"step dt must equal the lidar period {self.dt} s, got {dt}")
        xy, yaw = self._motion(cmd)
        vel = (xy[-1] - xy[0]) / self.dt
        stamp = self.stamp
        self.crowd.step(xy[0], vel)
        if self.traffic is not None:
            self.traffic.step(self.dt)
        frame = None
        if render:
            roll, pitch = self._vibration(self.time + self.lidar.col_time)
            poses = poses_from_xy_yaw(xy[:-1], yaw[:-1], self.preset.height, roll, pitch)
            sw = self.lidar.sweep(poses, self._people_batch(xy, yaw), self._rng_lidar, self._car_batch(xy, yaw))
            self.last_sweep = sw
            frame = Frame(stamp, sw.points, sw.time, sw.ring, sw.intensity)
        self._xy, self._yaw, self._vel = xy[-1].copy(), float(yaw[-1]), vel
        r, p = self._vibration(np.array([self.time + self.dt]))
        self._tilt = (float(r[0]), float(p[0]))
        self.k += 1
        self.track_t.append(self.stamp)
        self.track_xy.append(self.crowd.state.xy.copy())
        self.track_vel.append(self.crowd.state.vel.copy())
        self.track_heading.append(self.crowd.state.heading.copy())
        return frame

    def _slice_columns(self, xy: np.ndarray, yaw: np.ndarray, where: np.ndarray, reach: float):
        """Which columns of each azimuth slice may hit which of P bodies at `where` (S, P, 2) (one pose per slice),
        bodies that reach up to `reach` m from their centre: (hit (S, P, W), cols (S, W), dist (S, P))."""
        C, bounds, lidar = self.preset.columns, self.lidar.slice_bounds, self.lidar
        a = bounds[:-1]
        rel = where - xy[a][:, None, :]  # (S, P, 2)
        dist = np.hypot(rel[..., 0], rel[..., 1])
        centre = lidar.column_of_azimuth(np.arctan2(rel[..., 1], rel[..., 0]) - yaw[a][:, None])
        # half width of a body (incl. swinging arms and motion within the slice) + 1 deg
        half = (np.arcsin(np.clip(reach / np.maximum(dist, 1e-3), 0, 1)) + np.deg2rad(1.0)) * C / (2 * np.pi)
        width = int(np.max(np.diff(bounds)))
        cols = a[:, None] + np.arange(width)[None]  # (S, W), may run past the slice: masked below
        inside = cols < bounds[1:, None]
        off = np.abs((cols[:, None, :] - centre[..., None] + C / 2) % C - C / 2)  # (S, P, W)
        in_range = dist < self.preset.max_range + reach + 0.05  # people: the 0.5 m the simulator has always used
        hit = (off <= half[..., None]) & inside[:, None, :] & in_range[..., None]
        return hit, cols, dist

    def _batch(self, v, f, entry, k, who, hit, cols, dist, reflectivity, owner_offset: int = 0) -> PeopleBatch:
        """Bodies posed per slice -> a PeopleBatch: each body lifted to its slice's band (the band follows each
        vertex's triangles, not its position in the array: people_mesh groups vertices by part, not by body)."""
        entry_of_vertex = np.zeros(len(v), np.int64)
        entry_of_vertex[f.ravel()] = np.repeat(entry, 3)
        v[:, 2] += (BAND * k[entry_of_vertex]).astype(np.float32)
        col_hit = hit.any(1)  # (S, W)
        dmin = np.where(hit, dist[..., None], np.inf).min(1)  # (S, W) nearest body in each column
        order = np.argsort(cols[col_hit])
        return PeopleBatch(v, f, owner_offset + who[entry], reflectivity, cols[col_hit][order], dmin[col_hit][order])

    def _people_batch(self, xy: np.ndarray, yaw: np.ndarray) -> PeopleBatch | None:
        """Everyone posed at each slice's mid time, and the columns where a ray can hit someone
        (people are small: most columns are never cast against them)."""
        if self.n_people == 0:
            return None
        bounds = self.lidar.slice_bounds
        st = self.crowd.interpolate(0.5 * (bounds[:-1] + bounds[1:]) / self.preset.columns)  # fields (S, P, ...)
        hit, cols, dist = self._slice_columns(xy, yaw, st.xy, 0.45)
        used = hit.any(2)  # (S, P)
        if not used.any():
            return None
        k, who = np.nonzero(used)
        v, f, owner = people_mesh(st.xy[k, who], st.heading[k, who], st.phase[k, who], st.swing[k, who],
                                  self.crowd.height[who], self.crowd.width[who])
        return self._batch(v, f, owner, k, who, hit, cols, dist, self.crowd.reflectivity)

    def _car_batch(self, xy: np.ndarray, yaw: np.ndarray) -> PeopleBatch | None:
        """The street's moving cars as _people_batch poses people (instance ids after the people's)."""
        if self.traffic is None or self.traffic.n == 0:
            return None
        bounds = self.lidar.slice_bounds
        cxy, cyaw = self.traffic.at(0.5 * (bounds[:-1] + bounds[1:]) / self.preset.columns)
        hit, cols, dist = self._slice_columns(xy, yaw, cxy, REACH)
        used = hit.any(2)
        if not used.any():
            return None
        k, who = np.nonzero(used)
        v, f, entry = self.traffic.mesh(cxy[k, who], cyaw[k, who], who)
        refl = np.concatenate([np.zeros(self.n_people, np.float32), self.traffic.reflectivity])
        return self._batch(v, f, entry, k, who, hit, cols, dist - REACH + 0.45, refl, self.n_people)

    def snapshot(self) -> dict:
        """The session's full mutable state; restore(snapshot) returns to it exactly (e.g. after a look-ahead)."""
        return {"k": self.k, "xy": self._xy.copy(), "yaw": self._yaw, "vel": self._vel.copy(), "tilt": self._tilt,
                "lidar_rng": self._rng_lidar.bit_generator.state, "crowd": self.crowd.snapshot(),
                "tracks": len(self.track_t), "last_sweep": self.last_sweep,
                "traffic": None if self.traffic is None else self.traffic.snapshot()}

    def restore(self, snap: dict) -> None:
        self.k, self._xy, self._yaw = snap["k"], snap["xy"].copy(), snap["yaw"]
        self._vel, self._tilt = snap["vel"].copy(), snap["tilt"]
        self._rng_lidar.bit_generator.state = snap["lidar_rng"]
        self.crowd.restore(snap["crowd"])
        if self.traffic is not None:
            self.traffic.restore(snap["traffic"])
        n = snap["tracks"]
        del self.track_t[n:], self.track_xy[n:], self.track_vel[n:], self.track_heading[n:]
        self.last_sweep = snap["last_sweep"]

    def future_people(self, robot_xy: np.ndarray) -> np.ndarray:
        """True future of the crowd: people xy (n, A, 2) at the next n steps if the robot moves through
        robot_xy (n, 2) (one position per step end). The simulation is left exactly as it was."""
        robot_xy = np.asarray(robot_xy, float).reshape(-1, 2)
        snap = self.snapshot()
        out = np.zeros((len(robot_xy), self.n_people, 2))
        try:
            prev = self._xy
            for i, p in enumerate(robot_xy):
                out[i] = self.crowd.step(prev, (p - prev) / self.dt).xy
                prev = p
        finally:
            self.restore(snap)
        return out

    @property
    def done(self) -> bool:
        """True when the robot is within 0.5 m of the goal."""
        return bool(np.hypot(*(self._xy - self.goal)) < 0.5)

    def tracks(self) -> dict[str, np.ndarray]:
        """Pedestrian tracks so far, in the layout of gt/agents.npz: t (T,) stamps, xy (T, A, 2), vel (T, A, 2),
        present (T, A), heading (T, A) rad, radius (A,) collision radius, height (A,)."""
        n = self.n_people
        T = len(self.track_t)
        return {"t": np.array(self.track_t, np.float64), "xy": np.array(self.track_xy).reshape(T, n, 2),
                "vel": np.array(self.track_vel).reshape(T, n, 2), "present": np.ones((T, n), bool),
                "heading": np.array(self.track_heading).reshape(T, n),
                "radius": self.crowd.radius.copy(), "height": self.crowd.height.copy()}
