"""Closed-loop navigation among simulated crowds: `sogm nav --episodes N --predictor P --out DIR`.

Each episode: a seeded simulated session (sogm.simulator), a goal ~9 m of path away.
Every `replan_period` s the robot takes a lidar sweep, fills an SOGM with one predictor
(sogm.navigation.predictors), turns it into risk maps (sogm.costmap) and plans through them (sogm.planning.
spatiotemporal); between replans it follows the plan. People react to the robot (it is an ORCA agent).

Metrics (per episode; the table averages them):
    success          reached the goal (within goal_tolerance) before time_limit
    collision ratio  % of 0.1 s steps with the robot disc overlapping a person
    risk ratio       % of steps with a person closer than risk_margin to the robot disc
    time to finish   s, successful episodes only
    time stopped     % of steps with speed < 0.05 m/s
    contacts         each contact's start, length, speeds and geometry (ContactLog): who walked into whom
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation
from tqdm import tqdm

from sogm.core.grid import GridConfig
from sogm.costmap.nav2 import Nav2Costmap, disc_footprint
from sogm.costmap.risk import RiskConfig, compute_risk, static_risk
from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.planning.astar import cost_to_go
from sogm.tracking.perception import PerceptionConfig, StaticMap, cell_centres_world, robot_to_world
from sogm.navigation.predictors import (NETWORK_PREDICTORS, PREDICTORS, DeepFlowSOGM, DeepLinSOGM, DeepSOGM, GtSOGM, LinSOGM,
                                  NoPreds, Observation, Perceiver, SogmBuilder)
from sogm.navigation.simenv import EPISODE_VERSION, NavSim
from sogm.planning.spatiotemporal import PlannerConfig, SpatiotemporalPlanner
from sogm.core.workers import spawn_pool

CROWD_LEVELS = ("LOW", "MEDIUM", "HIGH")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class NavConfig:
    # s between replans (a multiple of the 0.1 s sim step); 0.2 since 2026-12-24 (0.4 before): with a forecast, 5 Hz
    # brings ~0.6x the collisions (benchmarks/RESULTS.md)
    replan_period: float = 0.2
    # s from a sweep to the robot driving the plan made from it (a multiple of the sim step): the time the robot's
    # computer takes to predict and plan. The simulator stands still while the robot thinks, so without it a
    # 190 ms network replan acts as early as a 40 ms tracker's
    latency: float = 0.0
    # DeepSOGM, DeepLinSOGM: None, the network runs in the replan, and `latency` covers it. A number of s (a
    # multiple of the sim step): the network runs beside the planner, and its forecast of a sweep reaches the
    # planner that long after the sweep; `latency` is then the planner's own (predictors.DeepSOGM)
    network_latency: float | None = None
    time_limit: float = 35.0  # s
    goal_distance: float = 9.0  # m of path from start to goal
    # GtSOGM rolls the crowd forward with ORCA steps of this many sim steps; 1 is exact, and its ~50 ms rollout is
    # most of a 72 ms GtSOGM replan (RESULTS.md; benchmarks/oracle_stride.py: stride 2 strays 0.5 m at 2 s, 95th
    # percentile)
    oracle_stride: int = 1
    goal_tolerance: float = 0.5  # m
    lookahead: float = 0.6  # s along the plan for the velocity command
    accel_max: float = 2.0  # m/s^2
    risk_margin: float = 0.3  # m, person closer than this to the robot disc counts as risky
    # fraction of people who do not avoid the robot (sogm.simulator.crowd): with every person
    # yielding as ORCA does, no predictor ever collides and the collision ratio compares nothing
    inattentive: float = 0.25
    # DeepSOGM: the last sweep's off-map points are occupied at t = 0 whatever the network says (predictors.py)
    observed_present: bool = True
    preset: str = "vlp32"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    risk: RiskConfig = field(default_factory=RiskConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    # the tracker reads every lidar sweep, as a robot's would; False: only the sweeps some replan reads (the
    # behaviour until 2026-12-23, when LinSOGM's tracks stepped 0.4 s, a replan period, at a time)
    track_every_sweep: bool = True

    def __post_init__(self):
        # multiples of the sim step are checked by run_episode, which knows the step
        positive = {"replan_period": self.replan_period, "time_limit": self.time_limit,
                    "goal_distance": self.goal_distance, "goal_tolerance": self.goal_tolerance,
                    "lookahead": self.lookahead, "accel_max": self.accel_max}
        not_negative = {"latency": self.latency, "risk_margin": self.risk_margin,
                        "network_latency": 0.0 if self.network_latency is None else self.network_latency}
        bad = [f"{k} must be > 0, got {v}" for k, v in positive.items() if not v > 0]
        bad += [f"{k} must be >= 0, got {v}" for k, v in not_negative.items() if not v >= 0]
        if self.oracle_stride < 1:
            bad.append(f"oracle_stride must be >= 1, got {self.oracle_stride}")
        if not 0.0 <= self.inattentive <= 1.0:
            bad.append(f"inattentive must be a fraction in [0, 1], got {self.inattentive}")
        if bad:
            raise SogmError("NavConfig: " + "; ".join(bad))


@dataclass
class EpisodeResult:
    seed: int
    crowd: str
    predictor: str
    people: int
    success: bool
    time_to_finish: float  # s (time_limit when it failed)
    collision_ratio: float  # %
    risk_ratio: float  # %
    stopped_ratio: float  # %
    static_contact_ratio: float  # % of steps touching a wall or object
    path_length: float  # m
    replans: int
    plan_ms: float  # mean wall time of predictor + risk + plan per replan
    contacts: list = field(default_factory=list)  # ContactLog.events
    # of plan_ms, the network's (DeepSOGM, DeepLinSOGM); with NavConfig.network_latency the network runs beside
    # the planner, whose own time is then plan_ms - network_ms
    network_ms: float = 0.0


class ContactLog:
    """The contacts of one episode, one event per person and touch: where collisions come from.

    Each event: t (s, start), duration (s), person_speed and robot_speed (m/s, at the start), approach_deg (where
    the person is seen from the robot: 0 straight ahead of its heading, 180 behind it), in_view_deg (where the
    robot is seen from the person: 0 straight ahead of their heading) and inattentive (the person ignores the
    robot). A person who walks into the robot's back with the robot in front of them reads approach ~180,
    in_view ~0; a robot that cuts across someone's path from their side reads approach ~0-90, in_view ~90."""

    def __init__(self, dt: float):
        self.dt, self.events, self._open = dt, [], {}

    @property
    def touching(self) -> bool:
        return bool(self._open)

    def update(self, t: float, gaps: np.ndarray, robot_xy: np.ndarray, robot_yaw: float, robot_speed: float,
               people_xy: np.ndarray, people_vel: np.ndarray, people_heading: np.ndarray,
               inattentive: np.ndarray) -> None:
        touching = set(np.flatnonzero(np.asarray(gaps) < 0).tolist())
        for a in list(self._open):
            if a not in touching:
                del self._open[a]
        for a in touching:
            if a in self._open:
                self._open[a]["duration"] = round(self._open[a]["duration"] + self.dt, 6)
                continue
            to_person = people_xy[a] - robot_xy
            bearing = np.arctan2(to_person[1], to_person[0])
            event = {"t": round(float(t), 6), "duration": round(self.dt, 6),
                     "person_speed": float(np.hypot(*people_vel[a])), "robot_speed": float(robot_speed),
                     "approach_deg": _angle_deg(bearing - robot_yaw),
                     "in_view_deg": _angle_deg(bearing + np.pi - people_heading[a]),
                     "inattentive": bool(inattentive[a])}
            self.events.append(event)
            self._open[a] = event


def _angle_deg(a: float) -> float:
    """|a| wrapped to [0, 180] degrees."""
    return float(abs(np.degrees((a + np.pi) % (2 * np.pi) - np.pi)))


@dataclass
class EpisodeTrace:
    """What the viewer replays: per step robot/people; per replan the costmap and timed plan (world frame)."""

    t: list = field(default_factory=list)
    robot_xy: list = field(default_factory=list)
    people_xy: list = field(default_factory=list)
    people_radius: np.ndarray | None = None
    goal: np.ndarray | None = None
    replan_t: list = field(default_factory=list)
    replan_pose: list = field(default_factory=list)
    plan_xy: list = field(default_factory=list)  # (K+1, 2) world
    plan_t: list = field(default_factory=list)  # (K+1,) s after the replan
    static_cost: list = field(default_factory=list)  # (H, W) uint8
    dynamic_cost: list = field(default_factory=list)  # (T', H, W) uint8, every `layer_stride`-th layer
    layer_stride: int = 5
    map_occupied: np.ndarray | None = None  # the static map (row = y)
    map_origin: np.ndarray | None = None  # world xy of cell (0, 0)'s centre
    map_resolution: float = 0.12
    dt: float = 0.1  # s between dynamic layers before striding

    def save(self, path: Path) -> None:
        from sogm.core.io import save_npz

        save_npz(path, t=np.array(self.t), robot_xy=np.array(self.robot_xy), people_xy=np.array(self.people_xy),
                 people_radius=self.people_radius, goal=self.goal, replan_t=np.array(self.replan_t),
                 replan_pose=np.array(self.replan_pose), plan_xy=np.array(self.plan_xy),
                 plan_t=np.array(self.plan_t), static_cost=np.array(self.static_cost),
                 dynamic_cost=np.array(self.dynamic_cost), layer_stride=np.int64(self.layer_stride),
                 map_occupied=self.map_occupied, map_origin=self.map_origin,
                 map_resolution=np.float64(self.map_resolution), dt=np.float64(self.dt))


def make_builder(name: str, static_map: StaticMap, env, run: str | None, cfg: NavConfig | None = None) -> SogmBuilder:
    if name == "nopreds":
        return NoPreds(static_map)
    if name == "linsogm":
        return LinSOGM(static_map)
    if name == "gtsogm":
        return GtSOGM(static_map, env.future_for_oracle)
    if name == "gtlinsogm":
        return GtSOGM(static_map, env.future_at_constant_velocity)
    if name == "gtblindsogm":
        return GtSOGM(static_map, env.future_without_robot)
    if name in NETWORK_PREDICTORS:
        if run is None:
            raise SogmError(f"--predictor {name} needs --run RUN (a trained run directory)")
        kind = {"deepsogm": DeepSOGM, "deeplinsogm": DeepLinSOGM, "deepflowsogm": DeepFlowSOGM}[name]
        cfg = cfg or NavConfig()
        return kind(static_map, run, observed_present=cfg.observed_present, network_latency=cfg.network_latency)
    raise SogmError(f"unknown predictor {name!r} (choose from {', '.join(PREDICTORS)})")


class Navigator:
    """The robot's brain for one episode: global cost-to-go, perception, SOGM, risk, plan, command."""

    def __init__(self, env, predictor: str, cfg: NavConfig, run: str | None = None, grid: GridConfig | None = None):
        self.env, self.cfg, self.grid = env, cfg, grid or GridConfig()
        m = env.static_map
        if abs(m.resolution - self.grid.dl) > 1e-9:
            raise SogmError(f"static map resolution {m.resolution} must equal the SOGM cell {self.grid.dl}")
        self.map = m
        self.builder = make_builder(predictor, m, self, run, cfg)
        self.perceiver = Perceiver(m, cfg.perception)
        self.planner = SpatiotemporalPlanner(cfg.planner, self.grid.dl)
        goal_cell = np.rint((env.goal - m.origin) / m.resolution).astype(int)[::-1]
        self.global_ctg = cost_to_go(static_risk(m.occupied.astype(np.float32), cfg.risk, m.resolution), goal_cell,
                                     env.robot_blocked, m.resolution, weight=cfg.planner.w_static)
        self.robot_disc = disc_footprint(env.robot_radius, self.grid.dl)
        # plans as (TimedPath in the robot frame at plan time, that pose, plan time)
        self.latest = None  # the last one made
        self.pending = []  # those not driven yet: their latency has not passed
        self.driven = None  # the one the robot follows now
        self.sweeps = {}  # sim step -> (Frame, T_world_sensor) of the sweeps the predictor may still read
        self.last_sweep_step = None
        self.last_maps = None

    # The GtSOGM oracle: the true future, with the robot moving on its current plan.
    def future_for_oracle(self, n_steps: int, dt: float):
        env = self.env
        t = np.arange(n_steps) * dt
        if self.driven is not None:
            path, pose, t_plan = self.driven
            tp = path.t + t_plan - env.time
            local = np.stack([np.interp(t, tp, path.xy[:, 0]), np.interp(t, tp, path.xy[:, 1])], -1)
            robot_xy = robot_to_world(local, pose)
        else:
            robot_xy = np.repeat(env.xy[None], n_steps, 0)
        return env.true_future(n_steps, robot_xy, self.cfg.oracle_stride)

    def future_without_robot(self, n_steps: int, dt: float):
        """GtBlindSOGM: the true future of the crowd rolled forward as if the robot were not there."""
        return self.env.true_future(n_steps, None, self.cfg.oracle_stride)

    def future_at_constant_velocity(self, n_steps: int, dt: float):
        """GtLinSOGM: every person now, moved on at their true present velocity."""
        people = self.env.sim.agents()
        t = np.arange(n_steps) * dt
        return people["xy"][None] + t[:, None, None] * people["vel"][None], people["radius"]

    def observe(self, frame, step: int) -> None:
        """The sweep rendered at sim step `step`."""
        T = self.env.T_world_sensor
        last = self.last_sweep_step  # the first sweep has no tracks to move: any dt serves
        self.perceiver.update(frame.points, T, self.env.dt * (step - last) if last is not None else
                              self.cfg.replan_period)
        self.last_sweep_step = step
        oldest = step - max(self.builder.frame_steps)
        self.sweeps = {k: v for k, v in self.sweeps.items() if k >= oldest}
        self.sweeps[step] = (frame, T)

    def replan(self, step: int) -> None:
        """Replan after sim step `step`, from the sweeps the predictor reads."""
        env = self.env
        pose = env.pose
        sweeps = [self.sweeps.get(step - s, (None, None)) for s in self.builder.frame_steps]
        obs = Observation(env.time, pose, [T for _, T in sweeps], env.dt, [f for f, _ in sweeps])
        sogm = self.builder.predict(obs, self.perceiver)
        maps = compute_risk(sogm, self.cfg.risk, self.grid, stamp=env.time, pose=pose)
        centres = cell_centres_world(pose, self.grid)
        ij = np.rint((centres - self.map.origin) / self.map.resolution).astype(int)
        h, w = self.global_ctg.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
        terminal = np.full(centres.shape[:2], np.inf)
        terminal[inside] = self.global_ctg[ij[inside][:, 1], ij[inside][:, 0]]
        blocked = binary_dilation(maps.static_occ >= self.cfg.risk.lethal_probability, structure=self.robot_disc)
        hg = self.grid.size // 2
        origin = (-hg * self.grid.dl, -hg * self.grid.dl)
        path = self.planner.plan(maps.dynamic, terminal, maps.static, blocked=blocked, origin=origin)
        self.latest = (path, pose, env.time)
        self.pending.append(self.latest)
        self.last_maps = maps

    def command(self, current_velocity: np.ndarray) -> np.ndarray:
        """World (vx, vy) towards the plan's point `lookahead` s ahead, speed- and acceleration-limited."""
        cfg, env = self.cfg, self.env
        while self.pending and env.time >= self.pending[0][2] + cfg.latency - 1e-9:
            self.driven = self.pending.pop(0)
        if self.driven is None:
            return np.zeros(2)
        if np.hypot(*(env.goal - env.xy)) < cfg.goal_tolerance:
            return np.zeros(2)
        p, pose, t_plan = self.driven
        elapsed = env.time - t_plan
        tt = np.clip(elapsed + cfg.lookahead, p.t[1], p.t[-1])
        target = np.array([np.interp(tt, p.t, p.xy[:, 0]), np.interp(tt, p.t, p.xy[:, 1])])
        target_w = robot_to_world(target[None], pose)[0]
        v = (target_w - env.xy) / max(tt - elapsed, env.dt)
        speed = np.hypot(*v)
        if speed > cfg.planner.v_max:
            v *= cfg.planner.v_max / speed
        dv = v - current_velocity
        lim = cfg.accel_max * env.dt
        n = np.hypot(*dv)
        return current_velocity + (dv * lim / n if n > lim else dv)


def run_episode(seed: int, crowd: str, predictor: str, cfg: NavConfig | None = None, run: str | None = None,
                trace: EpisodeTrace | None = None) -> EpisodeResult:
    """One closed-loop episode; deterministic for a seed. Fills `trace` when given."""
    cfg = cfg or NavConfig()
    env = NavSim(seed, crowd, cfg.preset, goal_distance=cfg.goal_distance, inattentive=cfg.inattentive)
    nav = Navigator(env, predictor, cfg, run)
    every = int(round(cfg.replan_period / env.dt))
    if every < 1 or abs(every * env.dt - cfg.replan_period) > 1e-6:
        raise SogmError(f"replan_period {cfg.replan_period} must be a multiple of the sim step {env.dt}")
    for name in ("latency", "network_latency"):
        value = getattr(cfg, name)
        if value is not None and (value < 0 or abs(value / env.dt - round(value / env.dt)) > 1e-6):
            raise SogmError(f"{name} {value} must be >= 0 and a multiple of the sim step {env.dt}")
    frame_steps = nav.builder.frame_steps
    n_steps = int(round(cfg.time_limit / env.dt))
    vel = np.zeros(2)
    collisions = risky = stopped = contact = 0
    contacts = ContactLog(env.dt)
    length, plan_s, replans, steps = 0.0, 0.0, 0, 0
    success = False
    if trace is not None:
        trace.goal, trace.people_radius = env.goal.copy(), env.people()[1]
        trace.map_occupied, trace.map_origin = env.static_map.occupied, env.static_map.origin
        trace.map_resolution, trace.dt = env.static_map.resolution, nav.grid.dt
    for k in range(n_steps):
        # every sweep for the tracker, or at least those some replan reads
        render = cfg.track_every_sweep or any((k + s + 1) % every == 0 for s in frame_steps)
        prev = env.xy
        frame = env.step(vel, render=render)
        steps += 1
        length += float(np.hypot(*(env.xy - prev)))
        speed = float(np.hypot(*vel))
        gaps = env.person_gaps()
        pc = float(gaps.min(initial=np.inf))
        collisions += pc < 0
        if pc < 0 or contacts.touching:
            people = env.sim.agents()
            contacts.update(env.time, gaps, env.xy, env.pose[2], speed, people["xy"], people["vel"],
                            people["heading"], env.sim.crowd.inattentive)
        risky += pc < cfg.risk_margin
        stopped += speed < 0.05
        contact += env.static_clearance() < 0
        if frame is not None:
            nav.observe(frame, k)
        if trace is not None:
            trace.t.append(env.time)
            trace.robot_xy.append(env.xy)
            trace.people_xy.append(env.people()[0])
        if np.hypot(*(env.goal - env.xy)) < cfg.goal_tolerance:
            success = True
            break
        if (k + 1) % every == 0:
            t0 = time.perf_counter()
            nav.replan(k)
            plan_s += time.perf_counter() - t0
            replans += 1
            if trace is not None:
                _record(trace, nav)
        vel = nav.command(vel)
    n = max(steps, 1)
    return EpisodeResult(seed, env.crowd_level, predictor, int(env.sim.n_people), success,
                         env.time if success else cfg.time_limit, 100.0 * collisions / n, 100.0 * risky / n,
                         100.0 * stopped / n, 100.0 * contact / n, length, replans,
                         1e3 * plan_s / max(replans, 1), contacts.events,
                         1e3 * getattr(nav.builder, "network_s", 0.0) / max(replans, 1))


def _record(trace: EpisodeTrace, nav: Navigator) -> None:
    cm = Nav2Costmap.from_risk(nav.last_maps)
    path, pose, t_plan = nav.latest
    trace.replan_t.append(t_plan)
    trace.replan_pose.append(pose.copy())
    trace.plan_xy.append(robot_to_world(path.xy, pose))
    trace.plan_t.append(path.t.copy())
    trace.static_cost.append(cm.static_cost)
    trace.dynamic_cost.append(cm.dynamic_cost[::trace.layer_stride])


# ---- many episodes ------------------------------------------------------------------------
def episode_plan(episodes: int, seed0: int = 0, crowds=CROWD_LEVELS) -> list[tuple[int, str]]:
    """(seed, crowd) for each episode: seeds count up, crowd levels cycle with the seed.

    The crowd is a function of the seed alone, so a range split across processes runs the same episodes as
    one process (it used to cycle from the first seed). LOW falls on seeds = 1 (mod 3), which keeps the
    episodes of benchmarks/RESULTS.md (ranges from seeds 100 and 151)."""
    return [(s, crowds[(s - 1) % len(crowds)]) for s in range(seed0, seed0 + episodes)]


def bootstrap_mean_ci(values, level: float = 0.95, n: int = 4000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over episodes: collisions come in a few long contacts, so
    their mean over ~50 episodes is uncertain by a large factor, and a table without the interval misleads."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return float("nan"), float("nan")
    means = v[np.random.default_rng(seed).integers(0, len(v), (n, len(v)))].mean(1)
    return float(np.quantile(means, (1 - level) / 2)), float(np.quantile(means, (1 + level) / 2))


def paired_ratio(a: list[EpisodeResult], b: list[EpisodeResult], key: str, level: float = 0.95, n: int = 4000,
                 seed: int = 0) -> tuple[float, float, float]:
    """mean(a.key) / mean(b.key) over the episodes both ran (same seed and crowd) and its bootstrap interval,
    resampling episodes in pairs (the same worlds for both predictors). NaN where b's mean is 0."""
    bk = {(r.seed, r.crowd): getattr(r, key) for r in b}
    pairs = np.array([(getattr(r, key), bk[(r.seed, r.crowd)]) for r in a if (r.seed, r.crowd) in bk], float)
    return _ratio_of_sums(pairs, level, n, seed)


def _ratio_of_sums(pairs: np.ndarray, level: float, n: int, seed: int) -> tuple[float, float, float]:
    """sum(a) / sum(b) of (E, 2) pairs (a, b) and its bootstrap interval over the pairs; NaN where sum(b) is 0."""
    if len(pairs) == 0 or pairs[:, 1].sum() == 0:
        return float("nan"), float("nan"), float("nan")
    pick = pairs[np.random.default_rng(seed).integers(0, len(pairs), (n, len(pairs)))]  # (n, E, 2)
    num, den = pick[..., 0].sum(1), pick[..., 1].sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(den > 0, num / den, np.where(num > 0, np.inf, np.nan))  # inf: b is 0 in that resample
    ratios = ratios[~np.isnan(ratios)]
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2], method="nearest")
    return float(pairs[:, 0].sum() / pairs[:, 1].sum()), float(lo), float(hi)


def paired_time_ratio(a: list[EpisodeResult], b: list[EpisodeResult], level: float = 0.95, n: int = 4000,
                      seed: int = 0) -> tuple[float, float, float, int]:
    """Time to finish of a over b's on the episodes both reached the goal in, its bootstrap interval over those
    episodes, and how many they are: each predictor's own mean covers the episodes it finished, and one that
    gives up on the hard ones looks fast."""
    bk = {(r.seed, r.crowd): r.time_to_finish for r in b if r.success}
    both = np.array([(r.time_to_finish, bk[(r.seed, r.crowd)]) for r in a if r.success and (r.seed, r.crowd) in bk],
                    float).reshape(-1, 2)
    return (*_ratio_of_sums(both, level, n, seed), len(both))


def summarise(results: list[EpisodeResult]) -> dict:
    if not results:
        return {}
    ok = [r for r in results if r.success]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else float("nan")  # noqa: E731
    return {"episodes": len(results), "success_rate": 100.0 * len(ok) / len(results),
            "collision_ratio": mean([r.collision_ratio for r in results]),
            "collision_ratio_ci95": bootstrap_mean_ci([r.collision_ratio for r in results]),
            "risk_ratio": mean([r.risk_ratio for r in results]),
            "time_to_finish": mean([r.time_to_finish for r in ok]),
            "stopped_ratio": mean([r.stopped_ratio for r in results]),
            "static_contact_ratio": mean([r.static_contact_ratio for r in results]),
            "plan_ms": mean([r.plan_ms for r in results]), "network_ms": mean([r.network_ms for r in results]),
            **contact_summary(results)}


def contact_summary(results: list[EpisodeResult]) -> dict:
    """How many contacts, the % that came from behind the robot (approach > 90 deg) and the mean speed of the
    people who made them."""
    events = [e for r in results for e in r.contacts]
    if not events:
        return {"contacts": 0, "contacts_from_behind": float("nan"), "contact_person_speed": float("nan")}
    behind = [e["approach_deg"] > 90 for e in events]
    return {"contacts": len(events), "contacts_from_behind": 100.0 * float(np.mean(behind)),
            "contact_person_speed": float(np.mean([e["person_speed"] for e in events]))}


def table(summaries: dict[str, dict]) -> str:
    head = ("| predictor | episodes | success % | collision ratio % (95 % interval) | risk ratio % | time to finish s "
            "| time stopped % | wall contact % | contacts (% from behind) | replan ms (of it the network) |")
    lines = [head, "|" + "---|" * 10]
    for name, s in summaries.items():
        lo, hi = s.get("collision_ratio_ci95", (float("nan"),) * 2)
        lines.append(f"| {name} | {s['episodes']} | {s['success_rate']:.1f} | {s['collision_ratio']:.2f} "
                     f"({lo:.2f}-{hi:.2f}) | {s['risk_ratio']:.2f} | {s['time_to_finish']:.2f} | "
                     f"{s['stopped_ratio']:.1f} | {s['static_contact_ratio']:.2f} | {s.get('contacts', 0)} "
                     f"({s.get('contacts_from_behind', float('nan')):.0f}) | {s['plan_ms']:.0f} "
                     f"({s.get('network_ms', 0.0):.0f}) |")
    return "\n".join(lines)


def plot(results: dict[str, list[EpisodeResult]], path: Path) -> None:
    """Bar charts of the metrics per predictor and crowd level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sogm.core.io import atomic_path

    metrics = [("collision_ratio", "collision ratio %"), ("risk_ratio", "risk ratio %"),
               ("time_to_finish", "time to finish s"), ("stopped_ratio", "time stopped %")]
    names = list(results)
    crowds = sorted({r.crowd for rs in results.values() for r in rs}, key=lambda c: CROWD_LEVELS.index(c)
                    if c in CROWD_LEVELS else 9)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6))
    width = 0.8 / max(len(names), 1)
    for ax, (key, label) in zip(axes, metrics):
        for i, name in enumerate(names):
            vals = []
            for c in crowds:
                rs = [r for r in results[name] if r.crowd == c and (key != "time_to_finish" or r.success)]
                vals.append(np.mean([getattr(r, key) for r in rs]) if rs else np.nan)
            ax.bar(np.arange(len(crowds)) + i * width, vals, width, label=name)
        ax.set_xticks(np.arange(len(crowds)) + width * (len(names) - 1) / 2, crowds)
        ax.set_title(label, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def _calibration_record(run: str) -> dict | None:
    """The run's calibration file as recorded with the episodes: a changed calibration is other settings."""
    from sogm.inference.calibration import CALIBRATION_FILE

    path = Path(run) / CALIBRATION_FILE
    return json.loads(path.read_text()) if path.exists() else None


def run_many(predictor: str, plan: list[tuple[int, str]], cfg: NavConfig, out: Path | None, run: str | None = None,
             traces: bool = False, workers: int = 1) -> list[EpisodeResult]:
    """Episodes with resume: each result is written to out/<predictor>/<seed>_<crowd>.json and reused.
    out/<predictor>/config.json records the settings; resuming with other settings is refused. `workers` > 1
    runs episodes in that many processes, the cores shared among them; every episode is seeded, so the results
    are the same as in one process."""
    if workers < 1:
        raise SogmError(f"workers must be >= 1, got {workers}")
    if predictor in NETWORK_PREDICTORS:  # before anything is written or any worker starts
        if not run:
            raise SogmError(f"predictor {predictor} needs a trained run")
        from sogm.inference.predict import Predictor

        Predictor.run_config(run)
    if out is not None:
        deep = predictor in NETWORK_PREDICTORS  # and so has a run (checked above)
        settings = {"nav": asdict(cfg), "run": str(Path(run).resolve()) if deep else None,
                    "episode_version": EPISODE_VERSION}
        if deep and (calibration := _calibration_record(run)) is not None:
            settings["calibration"] = calibration
        settings = json.loads(json.dumps(settings))  # tuples as lists, as they read back
        recorded = out / predictor / "config.json"
        if recorded.exists():
            old = json.loads(recorded.read_text())
            if old.get("episode_version", 1) != EPISODE_VERSION:
                raise SogmError(f"these episodes are of episode version {old.get('episode_version', 1)} and this "
                                f"sogm runs version {EPISODE_VERSION}, whose goals differ; choose a new --out", recorded)
            if _with_new_fields(old) != settings:
                raise SogmError("these episodes were run with other settings; choose a new --out or delete this "
                                "file", recorded)
        write_json(recorded, settings)
    paths = [None if out is None else out / predictor / f"{seed:04d}_{crowd}.json" for seed, crowd in plan]
    done = {i: read_episode(p) for i, p in enumerate(paths) if p is not None and p.exists()}
    jobs = [(seed, crowd, predictor, cfg, run, traces, paths[i]) for i, (seed, crowd) in enumerate(plan)
            if i not in done]
    bar = tqdm(total=len(plan), initial=len(done), desc=f"nav {predictor}", unit="ep")
    if workers == 1 or len(jobs) < 2:
        results = []
        for job in jobs:
            results.append(_episode_job(job))
            bar.update()
    else:
        import os

        threads = str(max(1, (os.cpu_count() or 1) // workers))
        saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
        os.environ.update(dict.fromkeys(THREAD_VARIABLES, threads))  # the children's BLAS and torch pools
        try:
            with spawn_pool(min(workers, len(jobs))) as pool:
                results = []
                for r in pool.map(_episode_job, jobs):  # in plan order; each episode is written as it ends
                    results.append(r)
                    bar.update()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    bar.close()
    new = iter(results)
    return [done[i] if i in done else next(new) for i in range(len(plan))]


def _with_new_fields(recorded: dict) -> dict:
    """The recorded settings with the fields added to NavConfig since they were written, at their defaults: a new
    field's default keeps the old behaviour, so episodes run before it existed resume."""
    defaults = json.loads(json.dumps({"nav": asdict(NavConfig())}))

    def fill(rec, new):
        out = dict(rec)
        for k, v in new.items():
            if k not in out:
                out[k] = v
            elif isinstance(v, dict) and isinstance(out[k], dict):
                out[k] = fill(out[k], v)
        return out

    return fill(recorded, defaults) if "nav" in recorded else recorded


def _episode_job(job) -> EpisodeResult:
    """One episode of run_many, written to its json (and trace) when it has a path."""
    seed, crowd, predictor, cfg, run, traces, path = job
    tr = EpisodeTrace() if traces else None
    r = run_episode(seed, crowd, predictor, cfg, run, tr)
    if path is not None:
        if tr is not None:
            tr.save(path.with_suffix(".trace.npz"))
        write_json(path, asdict(r))
    return r


def read_episode(path: Path) -> EpisodeResult:
    """One episode's json (run_many writes them) -> EpisodeResult; a clear error for a corrupt or foreign file."""
    try:
        return EpisodeResult(**json.loads(Path(path).read_text()))
    except (OSError, json.JSONDecodeError, TypeError) as e:
        raise SogmError(f"not a navigation episode ({e})", path) from None


def read_episodes(folder: Path) -> list[EpisodeResult]:
    """Every episode of a predictor folder (OUT/<predictor>/<seed>_<crowd>.json), in seed order."""
    folder = Path(folder)
    files = sorted(f for f in folder.glob("*.json") if f.name != "config.json")
    if not files:
        raise SogmError("no episodes here (a predictor folder of benchmarks/nav.py or sogm nav)", folder)
    return sorted((read_episode(f) for f in files), key=lambda r: (r.seed, r.crowd))


def common_episodes(rows: dict[str, list[EpisodeResult]]) -> dict[str, list[EpisodeResult]]:
    """Each row cut to the episodes (seed, crowd) that every row ran, so that rows compare like with like."""
    common = set.intersection(*({(r.seed, r.crowd) for r in rs} for rs in rows.values()))
    if not common:
        raise SogmError("the rows share no episode (same seed and crowd)")
    return {k: [r for r in rs if (r.seed, r.crowd) in common] for k, rs in rows.items()}


def compare_table(rows: dict[str, list[EpisodeResult]], against: list[str]) -> str:
    """A markdown table of the episodes every row ran, with collisions paired against each row in `against`."""
    rows = common_episodes(rows)
    n = len(next(iter(rows.values())))
    head = (f"| {n} common episodes | success % | collision ratio % | episodes with a contact | "
            + " | ".join(f"collisions / {a}" for a in against)
            + f" | time to finish s | time / {against[0]} (episodes both reached) | risk ratio % | "
            "contacts (% from behind) |")
    lines = [head, "|" + "---|" * (8 + len(against))]
    for name, rs in rows.items():
        s = summarise(rs)
        ratios = [("" if a == name else "%.2fx (%.2f-%.2f)" % paired_ratio(rs, rows[a], "collision_ratio"))
                  for a in against]
        lines.append(f"| {name} | {s['success_rate']:.1f} | {s['collision_ratio']:.2f} | "
                     f"{sum(r.collision_ratio > 0 for r in rs)} | " + " | ".join(ratios)
                     + f" | {s['time_to_finish']:.2f} | "
                     + ("" if name == against[0] else
                        "%.2fx (%.2f-%.2f, %d)" % paired_time_ratio(rs, rows[against[0]]))
                     + f" | {s['risk_ratio']:.2f} | {s['contacts']} "
                     f"({s['contacts_from_behind']:.0f}) |")
    return "\n".join(lines)


def crowd_table(rows: dict[str, list[EpisodeResult]]) -> str:
    """Success, collision ratio and time stopped per crowd level, on the episodes every row ran: where a
    predictor gains or loses is usually one crowd level, which the pooled row hides."""
    rows = common_episodes(rows)
    crowds = sorted({r.crowd for rs in rows.values() for r in rs},
                    key=lambda c: CROWD_LEVELS.index(c) if c in CROWD_LEVELS else len(CROWD_LEVELS))
    counts = {c: sum(r.crowd == c for r in next(iter(rows.values()))) for c in crowds}
    head = "| success % / collision ratio % / time stopped % | " + " | ".join(
        f"{c} ({counts[c]})" for c in crowds) + " |"
    lines = [head, "|" + "---|" * (1 + len(crowds))]
    for name, rs in rows.items():
        cells = []
        for c in crowds:
            s = summarise([r for r in rs if r.crowd == c])
            cells.append(f"{s['success_rate']:.0f} / {s['collision_ratio']:.2f} / {s['stopped_ratio']:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=6, help="episodes per predictor (crowd levels cycle)")
    p.add_argument("--predictor", nargs="+", default=["nopreds"], choices=PREDICTORS)
    p.add_argument("--run", help="trained run directory (for deepsogm and deeplinsogm)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--crowd", nargs="+", default=list(CROWD_LEVELS), help="crowd levels to cycle through")
    p.add_argument("--time-limit", type=float, default=NavConfig.time_limit)
    p.add_argument("--replan-period", type=float, default=NavConfig.replan_period)
    p.add_argument("--latency", type=float, default=NavConfig.latency,
                   help="s from a sweep to driving the plan made from it: the robot's compute time "
                        "(NavConfig.latency)")
    p.add_argument("--network-latency", type=float, default=NavConfig.network_latency,
                   help="deepsogm, deeplinsogm: run the network beside the planner, its forecast reaching the planner "
                        "this many s after its sweep (then --latency is the planner's own); default: in the replan")
    p.add_argument("--inattentive", type=float, default=NavConfig.inattentive,
                   help="fraction of people who do not avoid the robot")
    p.add_argument("--network-present-only", action="store_true",
                   help="deepsogm, deeplinsogm: t = 0 from the network alone, without the perceived points "
                        "(NavConfig.observed_present)")
    p.add_argument("--track-at-replans", action="store_true",
                   help="the tracker reads only the sweeps the replans read (NavConfig.track_every_sweep off)")
    p.add_argument("--trace", action="store_true", help="also save each episode's trace (for sogm.viz.nav_view)")
    p.add_argument("--workers", type=int, default=1, help="episodes run at once, in separate processes")


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise SogmError(f"--episodes must be >= 1, got {args.episodes}")
    if needs_run := [p for p in args.predictor if p in NETWORK_PREDICTORS and not args.run]:
        raise SogmError(f"--predictor {needs_run[0]} needs --run RUN (a trained run directory)")
    cfg = NavConfig(time_limit=args.time_limit, replan_period=args.replan_period, latency=args.latency,
                    network_latency=args.network_latency, inattentive=args.inattentive,
                    observed_present=not args.network_present_only, track_every_sweep=not args.track_at_replans)
    plan = episode_plan(args.episodes, args.seed, tuple(c.upper() for c in args.crowd))
    results = {p: run_many(p, plan, cfg, args.out, args.run, args.trace, args.workers) for p in args.predictor}
    summaries = {p: summarise(r) for p, r in results.items()}
    text = table(summaries)
    write_text(args.out / "table.md", text + "\n")
    write_json(args.out / "summary.json", summaries)
    plot(results, args.out / "metrics.png")
    print(text)
    print(f"wrote {args.out / 'table.md'}, summary.json, metrics.png and per-episode json under {args.out}")
    return 0
