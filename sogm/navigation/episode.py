"""One closed-loop navigation episode among a simulated crowd: the robot's Navigator and `run_episode`.

Each episode: a seeded simulated session (sogm.simulator), a goal ~9 m of path away.
Every `replan_period` s the robot takes a lidar sweep, fills an SOGM with one predictor
(sogm.navigation.predictors), turns it into risk maps (sogm.costmap) and plans through them (sogm.planning.
spatiotemporal); between replans it follows the plan. People react to the robot (it is an ORCA agent).

Metrics (per episode, EpisodeResult; sogm.navigation.stats averages them):
    success          reached the goal (within goal_tolerance) before time_limit
    collision ratio  % of 0.1 s steps with the robot disc overlapping a person
    risk ratio       % of steps with a person closer than risk_margin to the robot disc
    time to finish   s, successful episodes only
    time stopped     % of steps with speed < 0.05 m/s
    contacts         each contact's start, length, speeds and geometry (ContactLog): who walked into whom
An EpisodeTrace, when given, records what `sogm nav-view` replays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.core.io import save_npz
from sogm.costmap.nav2 import Nav2Costmap, disc_footprint
from sogm.costmap.risk import compute_risk, static_risk
from sogm.navigation.config import NavConfig
from sogm.navigation.localisation import LidarLocaliser
from sogm.navigation.map_update import SeenThrough
from sogm.navigation.predictors import (
    NETWORK_PREDICTORS,
    PREDICTORS,
    DeepFlowSOGM,
    DeepLinSOGM,
    DeepSOGM,
    GtSOGM,
    LinSOGM,
    NoPreds,
    Observation,
    Perceiver,
    SogmBuilder,
)
from sogm.navigation.prior_map import PriorMap, default_map_cache, prior_map, true_map
from sogm.navigation.simenv import NavSim
from sogm.planning.astar import cost_to_go
from sogm.planning.spatiotemporal import SpatiotemporalPlanner
from sogm.tracking.perception import StaticMap, cell_centres_world, robot_to_world

# the global cost-to-go through the robot's blocked cells, where its map holds no way to the goal: this many times
# the cost of a metre at static risk 1 (Navigator.cost_to_go)
SOFT_BLOCKED = 100.0
MAP_UPDATE_PERIOD = 1.0  # s: the cost-to-go is recomputed at most this often after the lidar cleared map cells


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
    # what the robot knew (NavConfig.map_source, pose_source; episodes from before they existed knew the truth)
    map_source: str = "true"
    pose_source: str = "true"
    # the believed pose against the true one over the episode's steps (0 with pose_source "true"): position (m)
    # and yaw (deg), mean and max
    position_error_mean: float = 0.0
    position_error_max: float = 0.0
    yaw_error_mean: float = 0.0
    yaw_error_max: float = 0.0
    localisation_ms: float = 0.0  # mean CPU time of localisation per sweep (one thread does it)
    localisation_ms_max: float = 0.0
    map_fixes: float = 0.0  # % of the scan-to-map registrations that fitted and corrected the odometry
    # m, the smallest gap between the robot's disc and a person's over the episode (negative: they overlapped;
    # nan for episodes from before it was measured)
    min_person_gap: float = float("nan")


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
    believed_xy: list = field(default_factory=list)  # per step, where the robot believed it was (world)
    true_map_occupied: np.ndarray | None = None  # the simulator's static map (map_occupied is the robot's)

    def save(self, path: Path) -> None:
        save_npz(path, t=np.array(self.t), robot_xy=np.array(self.robot_xy), people_xy=np.array(self.people_xy),
                 believed_xy=np.array(self.believed_xy), true_map_occupied=self.true_map_occupied,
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

    def __init__(self, env, predictor: str, cfg: NavConfig, run: str | None = None, grid: GridConfig | None = None,
                 planner=None):
        self.env, self.cfg, self.grid = env, cfg, grid or GridConfig()
        m = env.static_map
        if abs(m.resolution - self.grid.dl) > 1e-9:
            raise SogmError(f"static map resolution {m.resolution} must equal the SOGM cell {self.grid.dl}")
        self.map = m
        self.builder = make_builder(predictor, m, self, run, cfg)
        self.perceiver = Perceiver(m, cfg.perception)
        # planner: the hand-set cost's by default; one with `plan_sogm` (sogm.learch.LearnedPlanner, a learned
        # cost: NavConfig.cost) prices the states from the SOGM itself
        self.planner = planner if planner is not None else SpatiotemporalPlanner(cfg.planner, self.grid.dl)
        # a prior map (NavSim.use_map with its voxels) is kept up with what the lidar sees through
        voxels = getattr(env, "map_voxels", None)
        self.clearing = SeenThrough(m, voxels, cfg.perception.z_min, cfg.perception.z_max) if (
            voxels is not None and cfg.map_clearing) else None
        self.map_changed, self.ctg_time = False, env.time
        # (H, W) on the robot's map: the lasting crowd the route counts (NavConfig.crowd_route), and when it was seen
        self.crowd = np.zeros(m.occupied.shape, np.float32)
        self.crowd_time = env.time
        self.global_ctg = self.cost_to_go()
        self.robot_disc = disc_footprint(env.robot_radius, self.grid.dl)
        # plans as (TimedPath in the robot frame at plan time, that pose, plan time)
        self.latest = None  # the last one made
        self.pending = []  # those not driven yet: their latency has not passed
        self.driven = None  # the one the robot follows now
        self.sweeps = {}  # sim step -> (Frame, T_world_sensor) of the sweeps the predictor may still read
        self.last_sweep_step = None
        self.last_maps = None

    def cost_to_go(self) -> np.ndarray:
        """(H, W) the static cost-to-go to the goal on the robot's map (the planner's terminal cost). Where that map
        holds no way from the robot to the goal (a prior map's furniture that has gone since, on the way, at the start
        or at the goal), its blocked cells are passable at SOFT_BLOCKED times the cost, so that the robot sets off
        and its lidar can clear them; the simulator's own map always has a way."""
        env, m, cfg = self.env, self.map, self.cfg
        risk = static_risk(m.occupied.astype(np.float32), cfg.risk, m.resolution)
        if cfg.crowd_route > 0:
            risk = risk + cfg.crowd_route / cfg.planner.w_static * self.crowd
        goal_cell = np.rint((env.goal - m.origin) / m.resolution).astype(int)[::-1]
        ctg = cost_to_go(risk, goal_cell, env.robot_blocked, m.resolution, weight=cfg.planner.w_static)
        here = np.rint((env.xy - m.origin) / m.resolution).astype(int)[::-1]
        inside = (0 <= here[0] < ctg.shape[0]) and (0 <= here[1] < ctg.shape[1])
        if inside and np.isfinite(ctg[here[0], here[1]]):
            return ctg
        soft = risk + SOFT_BLOCKED / cfg.planner.w_static * env.robot_blocked
        return cost_to_go(soft, goal_cell, None, m.resolution, weight=cfg.planner.w_static)

    def update_map(self) -> None:
        """After the lidar cleared cells of the robot's map, or with a crowd on the route: its blocked cells and
        cost-to-go again, at most once a second (a cost-to-go over a building takes ~50 ms)."""
        crowded = self.cfg.crowd_route > 0 and self.last_maps is not None
        if not (self.map_changed or crowded) or self.env.time - self.ctg_time < MAP_UPDATE_PERIOD - 1e-9:
            return
        if self.map_changed:
            self.env.use_map(self.map)
        self.global_ctg = self.cost_to_go()
        self.map_changed, self.ctg_time = False, self.env.time

    def remember_crowd(self, dynamic: np.ndarray, ij: np.ndarray, inside: np.ndarray) -> None:
        """Where the local grid lies on the robot's map, the crowd the route counts becomes the forecast's dynamic
        risk averaged over its horizon (people who stay count, people passing through hardly); elsewhere what was
        seen fades with NavConfig.crowd_memory."""
        env = self.env
        self.crowd *= np.float32(np.exp(-(env.time - self.crowd_time) / self.cfg.crowd_memory))
        self.crowd_time = env.time
        cells = ij[inside]
        self.crowd[cells[:, 1], cells[:, 0]] = dynamic.mean(0)[inside]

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
            robot_xy = np.repeat(env.true_xy[None], n_steps, 0)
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
        if self.clearing is not None and self.clearing.update(frame.points, T):
            self.map_changed = True
        self.last_sweep_step = step
        oldest = step - max(self.builder.frame_steps)
        self.sweeps = {k: v for k, v in self.sweeps.items() if k >= oldest}
        self.sweeps[step] = (frame, T)

    def replan(self, step: int) -> None:
        """Replan after sim step `step`, from the sweeps the predictor reads."""
        env = self.env
        self.update_map()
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
        if self.cfg.crowd_route > 0:
            self.remember_crowd(maps.dynamic, ij, inside)
        blocked = binary_dilation(maps.static_occ >= self.cfg.risk.lethal_probability, structure=self.robot_disc)
        hg = self.grid.size // 2
        origin = (-hg * self.grid.dl, -hg * self.grid.dl)
        if hasattr(self.planner, "plan_sogm"):
            path = self.planner.plan_sogm(sogm, maps, terminal, blocked=blocked, origin=origin)
        else:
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


def robot_knowledge(env: NavSim, cfg: NavConfig, map_cache: Path | None = None) -> PriorMap | None:
    """Give the robot of `env` its map and pose source (NavConfig.map_source, pose_source): a prior map from the
    annotation of the building's mapping session (cached under map_cache, sogm.navigation.prior_map), a lidar
    localiser from the known start. -> the prior map, None with map_source "true"."""
    prior = None
    if cfg.map_source == "annotation":
        prior = prior_map(map_cache or default_map_cache(), env.seed, cfg.preset, cfg.mapping_frames)
        m, band = env.true_map, (cfg.perception.z_min, cfg.perception.z_max)
        robot_map = prior.static_map(m.origin, m.occupied.shape, m.resolution, *band)
        env.use_map(robot_map, prior.movable_voxels(robot_map, *band))
    if cfg.pose_source == "lidar":
        points = prior.points if prior is not None else true_map(env.sim.world).points
        lidar = env.sim.preset
        env.use_localiser(LidarLocaliser(env.true_pose, points, lidar.height, lidar.max_range, lidar.min_range,
                                         env.dt, cfg.localisation, seed=env.seed))
    return prior


def run_episode(seed: int, crowd: str, predictor: str, cfg: NavConfig | None = None, run: str | None = None,
                trace: EpisodeTrace | None = None, map_cache: Path | None = None, planner=None) -> EpisodeResult:
    """One closed-loop episode; deterministic for a seed. Fills `trace` when given. map_cache: the folder of
    prior maps (map_source "annotation"; sogm.navigation.prior_map.default_map_cache by default). planner: the
    learned cost's (NavConfig.cost; e.g. sogm.learch.LearnedPlanner.from_file(cfg.cost)), None for the hand-set."""
    cfg = cfg or NavConfig()
    check_planner(cfg, planner)
    env = NavSim(seed, crowd, cfg.preset, goal_distance=cfg.goal_distance, inattentive=cfg.inattentive,
                 crowd_behaviour=cfg.crowd_behaviour)
    robot_knowledge(env, cfg, map_cache)
    nav = Navigator(env, predictor, cfg, run, planner=planner)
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
    m = _Measures(env.dt)
    plan_s, replans = 0.0, 0
    success = False
    if trace is not None:
        trace.goal, trace.people_radius = env.goal.copy(), env.people()[1]
        trace.map_occupied, trace.map_origin = env.static_map.occupied, env.static_map.origin
        trace.map_resolution, trace.dt = env.static_map.resolution, nav.grid.dt
        trace.true_map_occupied = env.true_map.occupied
    for k in range(n_steps):
        # every sweep for the tracker, or at least those some replan reads
        render = cfg.track_every_sweep or any((k + s + 1) % every == 0 for s in frame_steps)
        prev = env.true_xy
        frame = env.step(vel, render=render)
        m.step(env, prev, vel, cfg.risk_margin)
        if frame is not None:
            nav.observe(frame, k)
        if trace is not None:
            trace.t.append(env.time)
            trace.robot_xy.append(env.true_xy)
            trace.believed_xy.append(env.xy)
            trace.people_xy.append(env.people()[0])
        if np.hypot(*(env.goal - env.true_xy)) < cfg.goal_tolerance:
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
    n = max(m.steps, 1)
    return EpisodeResult(seed, env.crowd_level, predictor, int(env.sim.n_people), success,
                         env.time if success else cfg.time_limit, 100.0 * m.collisions / n, 100.0 * m.risky / n,
                         100.0 * m.stopped / n, 100.0 * m.contact / n, m.length, replans,
                         1e3 * plan_s / max(replans, 1), m.contacts.events,
                         1e3 * getattr(nav.builder, "network_s", 0.0) / max(replans, 1),
                         cfg.map_source, cfg.pose_source, **m.localisation(env.localiser),
                         min_person_gap=m.min_gap)


def check_planner(cfg: NavConfig, planner) -> None:
    """A learned cost's planner comes with NavConfig.cost naming its file, and only then: the episodes record the
    cost they used, and a planner alone would go unrecorded."""
    if cfg.cost is not None and planner is None:
        raise SogmError(f"NavConfig.cost names a learned cost ({cfg.cost}) but no planner was given: build it "
                        "with sogm.learch.LearnedPlanner.from_file (sogm nav --cost does)")
    if planner is not None and cfg.cost is None:
        raise SogmError("a planner was given without NavConfig.cost naming its learned cost file")


class _Measures:
    """What an episode measures at each step, on the true robot: collisions, risk, stops, wall contacts, path
    length, contacts; and the believed pose's error."""

    def __init__(self, dt: float):
        self.collisions = self.risky = self.stopped = self.contact = self.steps = 0
        self.length = 0.0
        self.min_gap = float("inf")
        self.contacts = ContactLog(dt)
        self.errors = []  # (m, rad) per step

    def step(self, env: NavSim, prev: np.ndarray, vel: np.ndarray, risk_margin: float) -> None:
        self.steps += 1
        self.length += float(np.hypot(*(env.true_xy - prev)))
        speed = float(np.hypot(*vel))
        gaps = env.person_gaps()
        pc = float(gaps.min(initial=np.inf))
        self.min_gap = min(self.min_gap, pc)
        self.collisions += pc < 0
        if pc < 0 or self.contacts.touching:
            people = env.sim.agents()
            self.contacts.update(env.time, gaps, env.true_xy, env.true_pose[2], speed, people["xy"], people["vel"],
                                 people["heading"], env.sim.crowd.inattentive)
        self.risky += pc < risk_margin
        self.stopped += speed < 0.05
        self.contact += env.static_clearance() < 0
        if env.localiser is not None:
            self.errors.append(env.pose_error())

    def localisation(self, localiser) -> dict:
        """The EpisodeResult fields of the pose error and the localiser's cost (zeros without a localiser)."""
        if localiser is None or not self.errors:
            return {}
        e = np.array(self.errors)
        ms = np.array(localiser.ms)
        return {"position_error_mean": float(e[:, 0].mean()), "position_error_max": float(e[:, 0].max()),
                "yaw_error_mean": float(np.degrees(e[:, 1].mean())), "yaw_error_max": float(np.degrees(e[:, 1].max())),
                "localisation_ms": float(ms.mean()), "localisation_ms_max": float(ms.max()),
                "map_fixes": 100.0 * localiser.accepted / max(localiser.registrations, 1)}


def _record(trace: EpisodeTrace, nav: Navigator) -> None:
    cm = Nav2Costmap.from_risk(nav.last_maps)
    path, pose, t_plan = nav.latest
    trace.replan_t.append(t_plan)
    trace.replan_pose.append(pose.copy())
    trace.plan_xy.append(robot_to_world(path.xy, pose))
    trace.plan_t.append(path.t.copy())
    trace.static_cost.append(cm.static_cost)
    trace.dynamic_cost.append(cm.dynamic_cost[::trace.layer_stride])
