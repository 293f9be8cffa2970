"""NavEnv: `sogm nav`'s episodes as a Gymnasium environment, fast and planar.

An episode is sogm.navigation.simenv.NavSim's: the same seeded world, crowd (pyrvo ORCA people, a quarter of
them inattentive), start and goal as `sogm nav` for that seed and crowd level. The crowd is the simulator's own
Crowd, stepped as Simulation.step steps it (the robot one more ORCA agent); what NavEnv leaves out is the 3D
lidar: the robot senses with a planar scan (sogm.rl.raycast) against the world's 2D geometry and the people's
discs. One step is the simulator's 0.1 s.

Action: 2 numbers in [-1, 1]. Differential drive: linear velocity (-1 -> robot.v_min, 1 -> robot.v_max) and
angular velocity (times robot.w_max), reached within the acceleration limits. Holonomic: the velocity in the robot
frame (times robot.v_max, at most v_max long), the heading turning along the motion as `sogm nav`'s disc.
Observation (a flat float32 Box): the scan / max_range (B), the goal's distance / 10 m and its bearing's cos and
sin in the robot frame (3), the velocity / its limits (2), and with a forecast the grid stack (H x G x G).
Termination: the goal reached, or (terminate_on_collision) the robot's disc touching a person or an obstacle;
truncation: time_limit. A robot that would enter an obstacle stays where it was, stopped (a bumper), in both
cases. At an episode's end, info holds "reward_terms" (each term summed), "success", "collided", "nav_episode"
((seed, crowd); not "episode", which stable-baselines3's monitors fill with the return) and "measures" (sogm nav's
per-episode metrics).
"""

from __future__ import annotations

from collections import OrderedDict

import gymnasium as gym
import numpy as np

from sogm.navigation.episode import ContactLog
from sogm.navigation.runner import episode_plan
from sogm.navigation.simenv import NavSim
from sogm.rl import forecast, raycast
from sogm.rl.config import EnvConfig, RobotConfig
from sogm.rl.rewards import TERMS, StepState, reward_terms
from sogm.simulator.lidar import get_preset
from sogm.simulator.robot import integrate_twist
from sogm.tracking.perception import yaw_rotation

GOAL_SCALE = 10.0  # m: the goal distance's observation is d / GOAL_SCALE, clipped to [0, 10]


def observation(cfg: EnvConfig, scan: np.ndarray, pose: np.ndarray, vel: np.ndarray, goal: np.ndarray,
                grid: np.ndarray | None) -> np.ndarray:
    """The observation vector (module docstring) of a robot at pose (x, y, yaw) with velocity `vel` ((v, w), or the
    holonomic world velocity), its scan (B,) m and forecast grid (H, G, G) or None."""
    r = cfg.robot
    rot = yaw_rotation(pose[2])
    rel = rot.T @ (goal - pose[:2])
    bearing = np.arctan2(rel[1], rel[0])
    v = rot.T @ vel / r.v_max if r.drive == "holonomic" else np.array([vel[0] / r.v_max, vel[1] / r.w_max])
    parts = [scan / cfg.scan.max_range, [min(np.hypot(*rel) / GOAL_SCALE, 10.0), np.cos(bearing), np.sin(bearing)],
             np.clip(v, -1, 1)]
    if grid is not None:
        parts.append(grid.ravel())
    return np.concatenate(parts).astype(np.float32)


def observation_size(cfg: EnvConfig) -> int:
    """The observation vector's length: scan, goal (3), velocity (2) and the forecast grids."""
    f = cfg.forecast
    return cfg.scan.beams + 5 + (0 if f.source == "none" else len(f.horizons) * f.cells * f.cells)


def command(r: RobotConfig, action, yaw: float) -> np.ndarray:
    """The velocity an action asks for, before the acceleration limits: (v, w), or the holonomic world (vx, vy)."""
    a = np.clip(np.asarray(action, float).reshape(2), -1.0, 1.0)
    if r.drive == "holonomic":
        body = a * r.v_max
        body = body * min(1.0, r.v_max / max(np.hypot(*body), 1e-12))
        return yaw_rotation(yaw) @ body
    return np.array([r.v_min + 0.5 * (a[0] + 1.0) * (r.v_max - r.v_min), a[1] * r.w_max])


def accelerate(r: RobotConfig, vel: np.ndarray, target: np.ndarray, dt: float) -> np.ndarray:
    """The velocity after one step towards `target` within the acceleration limits."""
    dv = target - vel
    if r.drive == "holonomic":
        return vel + dv * min(1.0, r.a_max * dt / max(np.hypot(*dv), 1e-12))
    return vel + np.clip(dv, [-r.a_max * dt, -r.alpha_max * dt], [r.a_max * dt, r.alpha_max * dt])


def move(r: RobotConfig, xy: np.ndarray, yaw: float, vel: np.ndarray, dt: float) -> tuple[np.ndarray, float]:
    """Where the robot ends a step at its velocity: an arc for the differential drive (the simulator's own
    integrate_twist), a line for the disc with its heading along the motion (as Simulation's drive "xy")."""
    if r.drive == "holonomic":
        new_yaw = np.arctan2(vel[1], vel[0]) if np.hypot(*vel) > 1e-3 else yaw
        return xy + dt * vel, float(new_yaw)
    out, th = integrate_twist(xy, yaw, vel[0], vel[1], np.array([dt]))
    return out[0], float((th[0] + np.pi) % (2 * np.pi) - np.pi)


def world_velocity(r: RobotConfig, yaw: float, vel: np.ndarray) -> np.ndarray:
    if r.drive == "holonomic":
        return np.array(vel, float)
    return vel[0] * np.array([np.cos(yaw), np.sin(yaw)])


class Episode:
    """One episode's world and crowd as it starts: NavSim (the navigation benchmark's set-up), the scan's static
    geometry, and the crowd's snapshot to restart it exactly."""

    def __init__(self, seed: int, crowd: str, cfg: EnvConfig):
        self.seed, self.crowd = int(seed), str(crowd).upper()
        self.nav = NavSim(seed, self.crowd, cfg.preset, goal_distance=cfg.goal_distance, inattentive=cfg.inattentive)
        self.scene = raycast.static_scene(self.nav.sim.world, cfg.scan.geometry, get_preset(cfg.preset).height)
        self.start = self.nav.true_pose
        self.goal = self.nav.goal.copy()
        self.snapshot = self.nav.sim.crowd.snapshot()

    def restart(self) -> None:
        self.nav.sim.crowd.restore(self.snapshot)


class NavEnv(gym.Env):
    """The fast planar navigation environment (module docstring). episodes: the (seed, crowd) pool resets draw
    from (EnvConfig.seed, episodes, crowds by default); reset(options={"episode": (seed, crowd)}) picks one."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: EnvConfig | None = None, episodes: list[tuple[int, str]] | None = None):
        self.cfg = cfg = cfg or EnvConfig()
        self.episodes = episodes or episode_plan(cfg.episodes, cfg.seed, tuple(c.upper() for c in cfg.crowds))
        self.cache: OrderedDict = OrderedDict()
        self.dt = get_preset(cfg.preset).period
        self.limit = int(round(cfg.time_limit / self.dt))
        b = cfg.scan.beams
        self.grid_size = observation_size(cfg) - b - 5
        self.centres = forecast.grid_centres(cfg.forecast)
        low = np.concatenate([np.zeros(b), [0.0, -1.0, -1.0, -1.0, -1.0], np.zeros(self.grid_size)])
        high = np.concatenate([np.ones(b), [10.0, 1.0, 1.0, 1.0, 1.0], np.ones(self.grid_size)])
        self.observation_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.ep: Episode | None = None

    # ---- episodes ------------------------------------------------------------------------------
    def _episode(self, pick: tuple[int, str] | None) -> Episode:
        """The episode `pick`, or one drawn from the pool: from the cache, or (new_world) one not in it."""
        # the same two draws whatever the cache holds, so that a seeded reset leaves the generator the same
        u, j = self.np_random.random(), int(self.np_random.integers(2 ** 31))
        if pick is None:
            fresh = [e for e in self.episodes if e not in self.cache]
            if not self.cache or (fresh and u < self.cfg.new_world):
                pick = fresh[j % len(fresh)] if fresh else self.episodes[0]
            else:
                pick = list(self.cache)[j % len(self.cache)]
        pick = (int(pick[0]), str(pick[1]).upper())
        if pick not in self.cache:
            self.cache[pick] = Episode(*pick, self.cfg)
            while len(self.cache) > self.cfg.cache:
                self.cache.popitem(last=False)
        ep = self.cache[pick]
        ep.restart()
        return ep

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.ep = self._episode((options or {}).get("episode"))
        self.xy, self.yaw = self.ep.start[:2].copy(), float(self.ep.start[2])
        self.vel = np.zeros(2)  # (v, w) for the differential drive, the world (vx, vy) for the holonomic disc
        self.k = 0
        self.terms = dict.fromkeys(TERMS, 0.0)
        self.m = {"collisions": 0, "risky": 0, "stopped": 0, "contact": 0, "length": 0.0}
        self.contacts = ContactLog(self.dt)
        self.goal_dist = float(np.hypot(*(self.ep.goal - self.xy)))
        self.scan, self.hit = self._cast()
        return self._observation(), {"nav_episode": (self.ep.seed, self.ep.crowd)}

    # ---- sensing -------------------------------------------------------------------------------
    def _people(self) -> np.ndarray:
        crowd = self.ep.nav.sim.crowd
        return np.column_stack([crowd.state.xy, crowd.radius]) if crowd.n else np.zeros((0, 3))

    def _cast(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.cfg.scan
        return raycast.cast(self.xy, self.yaw, s.beams, s.max_range, self.ep.scene, self._people())

    def world_velocity(self) -> np.ndarray:
        return world_velocity(self.cfg.robot, self.yaw, self.vel)

    def _observation(self) -> np.ndarray:
        grid = self._forecast() if self.grid_size else None
        return observation(self.cfg, self.scan, np.array([*self.xy, self.yaw]), self.vel, self.ep.goal, grid)

    def seen_people(self) -> np.ndarray:
        """Indices of the people some beam's nearest hit is on."""
        first = len(self.ep.scene.segments) + len(self.ep.scene.discs)
        return np.unique(self.hit[self.hit >= first] - first)

    def _forecast(self) -> np.ndarray:
        f, crowd = self.cfg.forecast, self.ep.nav.sim.crowd
        pose = np.array([*self.xy, self.yaw])
        if f.source == "oracle":
            fut = forecast.oracle_futures(f, self.ep.nav, self.xy, self.world_velocity(), self.dt)
            return forecast.draw(self.centres, f, pose, fut, crowd.radius)
        seen = self.seen_people()
        fut = forecast.linear_futures(f, crowd.state.xy, crowd.state.vel, seen)
        return forecast.draw(self.centres, f, pose, fut, crowd.radius[seen])

    # ---- acting --------------------------------------------------------------------------------
    def command(self, action) -> np.ndarray:
        return command(self.cfg.robot, action, self.yaw)

    def _accelerate(self, target: np.ndarray) -> np.ndarray:
        return accelerate(self.cfg.robot, self.vel, target, self.dt)

    def _move(self) -> tuple[np.ndarray, float]:
        return move(self.cfg.robot, self.xy, self.yaw, self.vel, self.dt)

    def step(self, action):
        cmd = self.command(action)
        self.vel = self._accelerate(cmd)
        crowd, world = self.ep.nav.sim.crowd, self.ep.nav.sim.world
        prev = self.xy
        xy, yaw = self._move()
        bumped = float(world.clearance(xy[None])[0]) < self.cfg.robot.radius
        if bumped:  # a bumper: the robot stays where it was, stopped
            self.vel = np.zeros(2)
        # as Simulation.step: people see the robot's velocity (after the bumper, as in sogm nav --policy)
        crowd.step(prev, self.world_velocity())
        if not bumped:
            self.xy, self.yaw = xy, yaw
        self.k += 1
        people = self._people()
        gaps = np.hypot(*(people[:, :2] - self.xy).T) - people[:, 2] - self.cfg.robot.radius
        self.scan, self.hit = self._cast()
        before, self.goal_dist = self.goal_dist, float(np.hypot(*(self.ep.goal - self.xy)))
        reached = self.goal_dist < self.cfg.goal_tolerance
        collided = bumped or bool((gaps < 0).any())
        state = StepState(before, self.goal_dist, self.scan, reached, collided, cmd,
                          self.cfg.robot.drive == "holonomic", float(gaps.min(initial=np.inf)))
        terms = reward_terms(state, self.cfg.reward)
        for name, value in terms.items():
            self.terms[name] += value
        self._measure(prev, gaps, bumped)
        terminated = reached or (collided and self.cfg.terminate_on_collision)
        truncated = not terminated and self.k >= self.limit
        info = self._end_info(reached) if terminated or truncated else {}
        info["collided"] = collided
        return self._observation(), float(sum(terms.values())), terminated, truncated, info

    # ---- measuring -----------------------------------------------------------------------------
    def _measure(self, prev: np.ndarray, gaps: np.ndarray, bumped: bool) -> None:
        """sogm nav's per-step metrics (sogm.navigation.episode._Measures), on this robot."""
        m, speed = self.m, float(np.hypot(*self.world_velocity()))
        m["length"] += float(np.hypot(*(self.xy - prev)))
        nearest = float(gaps.min(initial=np.inf))
        m["collisions"] += nearest < 0
        m["risky"] += nearest < self.cfg.risk_margin
        m["stopped"] += speed < 0.05
        m["contact"] += bumped  # the robot only ever stands clear of obstacles or was stopped by one
        if nearest < 0 or self.contacts.touching:
            st, crowd = self.ep.nav.sim.crowd.state, self.ep.nav.sim.crowd
            self.contacts.update(self.k * self.dt, gaps, self.xy, self.yaw, speed, st.xy, st.vel, st.heading,
                                 crowd.inattentive)

    def _end_info(self, reached: bool) -> dict:
        n = max(self.k, 1)
        m = self.m
        measures = {"seed": self.ep.seed, "crowd": self.ep.crowd, "people": int(self.ep.nav.sim.crowd.n),
                    "success": bool(reached), "time_to_finish": self.k * self.dt if reached else self.cfg.time_limit,
                    "collision_ratio": 100.0 * m["collisions"] / n, "risk_ratio": 100.0 * m["risky"] / n,
                    "stopped_ratio": 100.0 * m["stopped"] / n, "static_contact_ratio": 100.0 * m["contact"] / n,
                    "path_length": m["length"], "contacts": list(self.contacts.events), "steps": self.k}
        return {"reward_terms": dict(self.terms), "success": bool(reached),
                "nav_episode": (self.ep.seed, self.ep.crowd), "measures": measures}


def make_vec_env(cfg: EnvConfig, n: int, seed: int = 0, processes: bool = False):
    """n NavEnvs as a stable-baselines3 VecEnv (one process, or one each with `processes`), each seeded
    seed + i, with VecMonitor's episode returns and lengths (and "success") for the logs."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor  # slow to import

    fns = [_env_factory(cfg) for _ in range(n)]
    venv = SubprocVecEnv(fns, start_method="spawn") if processes and n > 1 else DummyVecEnv(fns)
    venv.seed(seed)
    return VecMonitor(venv, info_keywords=("success",))


def _env_factory(cfg: EnvConfig):
    return lambda: NavEnv(cfg)
