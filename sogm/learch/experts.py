"""Synthetic experts in the simulator: the project's planner driven by a hidden cost, imperfectly.

An expert is a `sogm nav` robot (sogm.navigation.episode.Navigator: its predictor fills the SOGM, it follows its
plan 0.6 s ahead under an acceleration limit) whose replan plans through a hidden per-state cost
(a LearnedCost, by default log-linear with DEFAULT_HIDDEN) instead of the hand-set one. What makes it imperfect,
each switchable (ExpertConfig):
    noise        its driven velocity is off by Gaussian noise (m/s)
    cost_noise   at every replan its log-cost carries a smooth random field: small, changing detours
    detours      now and then it imagines an obstacle ahead of it for a while, and drives around it: the
                 timesteps whose remainder holds such a detour are `flags` in the demonstration (the filter's truth)
    sight        it sees people only this close: people appear, and it replans mid-course
It knows its world exactly (the simulator's map and pose, as NavConfig map_source / pose_source "true"). Each
timestep's record is what it saw and planned with: its SOGM, its terminal (the global static cost-to-go on its
local grid) and its own plan (`expert_plans`, for evaluation only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from sogm.core.errors import SogmError
from sogm.learch.cost import LOG_COST_CLIP, LearnedCost, space_for
from sogm.learch.demos import Demonstration, quantise
from sogm.learch.planner import StateCostPlanner, sample_world_field
from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator
from sogm.navigation.predictors import Observation
from sogm.navigation.simenv import NavSim
from sogm.tracking.perception import cell_centres_world, robot_to_world, world_to_robot

# The default hidden cost: people (risk and distance) matter most, then walls (risk and distance).
DEFAULT_HIDDEN = {"constant": 0.0, "static_risk": 1.0, "dynamic_risk": 2.5, "structure_distance": -0.5,
                  "person_distance": -1.5}
ORACLES = ("gtsogm", "gtlinsogm", "gtblindsogm")  # predictors that read no lidar: the sweeps need no rendering


@dataclass(frozen=True)
class ExpertConfig:
    predictor: str = "gtsogm"  # whose SOGM the expert sees (sogm nav --predictor; network ones need a run)
    goal_distance: float = 8.0  # m of path from start to goal
    replan_period: float = 0.3  # s: a timestep of the demonstration per replan
    time_limit: float = 25.0  # s
    inattentive: float = 0.25  # share of people who ignore the robot
    noise: float = 0.05  # m/s, std of the driven velocity's noise (while it moves)
    cost_noise: float = 0.2  # std of the smooth random log-cost field drawn at every replan
    noise_length: float = 0.5  # m, that field's correlation length
    detour_rate: float = 0.0  # imagined obstacles per second
    detour_duration: float = 2.0  # s each lasts
    detour_cost: float = 3.0  # its log-cost
    detour_radius: float = 0.6  # m
    sight: float | None = None  # m: people farther than this are not in its SOGM; None: the whole grid

    def __post_init__(self):
        if self.replan_period <= 0 or self.goal_distance <= 0 or self.time_limit <= 0:
            raise SogmError("ExpertConfig: replan_period, goal_distance and time_limit must be > 0")
        if min(self.noise, self.cost_noise, self.detour_rate) < 0:
            raise SogmError("ExpertConfig: noise, cost_noise and detour_rate must be >= 0")


def within_sight(sogm: np.ndarray, sight: float | None, dl: float) -> np.ndarray:
    """The SOGM with its dynamic channel cut beyond `sight` m of the centre cell (None: unchanged)."""
    if sight is None:
        return sogm
    h, w = sogm.shape[2:]
    ax_r, ax_c = (np.arange(h) - h // 2) * dl, (np.arange(w) - w // 2) * dl
    out = sogm.copy()
    out[:, 2] *= (np.hypot(ax_r[:, None], ax_c[None, :]) <= sight)[None]
    return out


class ExpertNavigator(Navigator):
    """A Navigator whose replans plan through the hidden cost, with the ExpertConfig's imperfections."""

    def __init__(self, env, hidden: LearnedCost, cfg: ExpertConfig, nav: NavConfig, rng: np.random.Generator,
                 run: str | None = None):
        super().__init__(env, cfg.predictor, nav, run)
        self.hidden, self.xcfg, self.rng = hidden, cfg, rng
        self.expert = StateCostPlanner(hidden.planner, self.grid.dl)
        self.records = []  # (stamp, pose, sogm uint8, terminal, plan world xy)
        self.detours = []  # [start, end, world xy] of imagined obstacles

    def _imagined(self, pose: np.ndarray, now: float, half: int) -> np.ndarray:
        """(h, w) log-cost of the imagined obstacle (0 without one); starts one now and then."""
        cfg = self.xcfg
        active = [d for d in self.detours if d[0] <= now < d[1]]
        if not active and cfg.detour_rate > 0 and self.rng.random() < cfg.detour_rate * cfg.replan_period \
                and self.latest is not None:
            path, p0, _ = self.latest
            ahead = robot_to_world(path.xy[min(5, len(path.xy) - 1)][None], p0)[0] + self.rng.normal(0, 0.3, 2)
            self.detours.append([now, now + cfg.detour_duration, ahead])
            active = self.detours[-1:]
        ax = (np.arange(2 * half + 1) - half) * self.grid.dl
        out = np.zeros((2 * half + 1, 2 * half + 1))
        for _, _, xy in active:
            local = world_to_robot(xy[None], pose)[0]
            out[np.hypot(ax[None, :] - local[0], ax[:, None] - local[1]) <= cfg.detour_radius] = cfg.detour_cost
        return out

    def _noise(self, half: int) -> np.ndarray:
        cfg = self.xcfg
        if cfg.cost_noise <= 0:
            return np.zeros((2 * half + 1, 2 * half + 1))
        field = gaussian_filter(self.rng.normal(size=(2 * half + 1,) * 2), cfg.noise_length / self.grid.dl)
        return cfg.cost_noise * field / max(float(field.std()), 1e-9)

    def replan(self, step: int) -> None:
        env = self.env
        pose = env.pose
        sweeps = [self.sweeps.get(step - s, (None, None)) for s in self.builder.frame_steps]
        obs = Observation(env.time, pose, [T for _, T in sweeps], env.dt, [f for f, _ in sweeps])
        sogm = within_sight(self.builder.predict(obs, self.perceiver), self.xcfg.sight, self.grid.dl)
        terminal = sample_world_field(self.global_ctg, self.map.origin, self.map.resolution,
                                      cell_centres_world(pose, self.grid))
        space = space_for(self.hidden, sogm, self.grid.dl)
        log_c = self.hidden.log_cost(space.features) + (self._noise(space.half) +
                                                        self._imagined(pose, env.time, space.half))[None]
        cost = self.hidden.planner.dt * np.exp(np.clip(log_c, -LOG_COST_CLIP, LOG_COST_CLIP))
        path = self.expert.plan_states(cost, space.crop(terminal), space.blocked)
        self.latest = (path, pose, env.time)
        self.pending.append(self.latest)
        self.records.append((env.time, pose, quantise(sogm), terminal, robot_to_world(path.xy, pose)))

    def flags(self, stamps: np.ndarray) -> np.ndarray:
        """(N,) the timesteps whose remainder within the horizon holds an imagined detour."""
        horizon = self.hidden.planner.horizon
        out = np.zeros(len(stamps), bool)
        for start, end, _ in self.detours:
            out |= (stamps >= start - horizon) & (stamps < end)
        return out


def _true_xy(env: NavSim) -> np.ndarray:
    return env.sim.robot_pose[:2, 3].copy()


def expert_demo(seed: int, crowd: str, hidden: LearnedCost, cfg: ExpertConfig | None = None,
                run: str | None = None) -> Demonstration:
    """One episode of a synthetic expert (seeded: the same arguments give the same demonstration)."""
    cfg = cfg or ExpertConfig()
    # crowd_route 0: a demonstration's terminal is the walls' cost-to-go, as the learner's (the hidden cost prices
    # the crowd)
    nav = NavConfig(replan_period=cfg.replan_period, inattentive=cfg.inattentive, time_limit=cfg.time_limit,
                    crowd_route=0.0)
    env = NavSim(seed, crowd, nav.preset, goal_distance=cfg.goal_distance, inattentive=cfg.inattentive)
    rng = np.random.default_rng([seed, 0x1EA6C])
    expert = ExpertNavigator(env, hidden, cfg, nav, rng, run)
    every = int(round(cfg.replan_period / env.dt))
    if every < 1 or abs(every * env.dt - cfg.replan_period) > 1e-6:
        raise SogmError(f"replan_period {cfg.replan_period} must be a multiple of the sim step {env.dt}")
    render = cfg.predictor not in ORACLES
    vel = np.zeros(2)
    track_t, track_xy = [env.time], [_true_xy(env)]
    for k in range(int(round(cfg.time_limit / env.dt))):
        frame = env.step(vel, render=render)
        if frame is not None:
            expert.observe(frame, k)
        track_t.append(env.time)
        track_xy.append(_true_xy(env))
        if np.hypot(*(env.goal - track_xy[-1])) < nav.goal_tolerance:
            break
        if (k + 1) % every == 0:
            expert.replan(k)
        vel = expert.command(vel)
        if np.hypot(*vel) > 0.05 and cfg.noise > 0:
            vel = vel + rng.normal(0.0, cfg.noise, 2)
    if not expert.records:
        raise SogmError(f"the expert of episode {seed} {crowd} never replanned (time_limit {cfg.time_limit} s)")
    stamps, poses, sogm, terminal, plans = (np.array(v) for v in zip(*expert.records))
    meta = {"source": "simulator", "seed": int(seed), "crowd": str(crowd).upper(), "predictor": cfg.predictor,
            "expert": dataclasses.asdict(cfg), "hidden": hidden.to_json(), "reached": bool(
                np.hypot(*(env.goal - track_xy[-1])) < nav.goal_tolerance), "detours": len(expert.detours)}
    return Demonstration("expert", stamps, poses, env.goal.copy(), sogm, expert.grid.dl, expert.grid.dt, meta,
                         np.array(track_t), np.array(track_xy), terminal.astype(np.float32), None, plans,
                         expert.flags(stamps))
