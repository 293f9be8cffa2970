"""The settings of a navigation episode (NavConfig) and the crowd levels episodes cycle through.

`sogm nav --config FILE --set section.field=value` reads the same fields (sogm.core.settings); configs/nav.json is
the full default config, the one of the reference navigation table (benchmarks/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sogm.core.errors import SogmError
from sogm.costmap.risk import RiskConfig
from sogm.navigation.localisation import LocalisationConfig
from sogm.planning.spatiotemporal import PlannerConfig
from sogm.simulator.crowd import BEHAVIOURS
from sogm.tracking.perception import PerceptionConfig

CROWD_LEVELS = ("LOW", "MEDIUM", "HIGH")
MAP_SOURCES = ("annotation", "true")
POSE_SOURCES = ("lidar", "true")


@dataclass(frozen=True)
class NavConfig:
    # s between replans (a multiple of the 0.1 s sim step): with a forecast, 5 Hz brings ~0.6x the collisions of
    # 2.5 Hz (benchmarks/RESULTS.md)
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
    # the people's goals: "random" (drawn in the free space) or "intent" (the building's routines: places they
    # visit at their own rates, lines, groups; sogm.simulator.intent), as `sogm simulate --crowd-behaviour`
    crowd_behaviour: str = "random"
    # The global route counts people who stay: a metre through a cell whose forecast dynamic risk, averaged over
    # the forecast's horizon, is 1 costs this many extra metres of the route (0: the route sees walls only). A jam
    # a way round avoids is then priced beyond the local planner's 4 s horizon (Navigator.remember_crowd)
    crowd_route: float = 10.0
    # s: how long a crowd seen on the route is remembered after the robot looks away (exponential decay), so
    # that the route does not swing back through a jam the moment it leaves the local grid
    crowd_memory: float = 10.0
    # DeepSOGM: the last sweep's off-map points are occupied at t = 0 whatever the network says (predictors.py)
    observed_present: bool = True
    preset: str = "vlp32"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    risk: RiskConfig = field(default_factory=RiskConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    # the tracker reads every lidar sweep, as a robot's would; False: only the sweeps some replan reads, so that
    # its tracks step a replan period at a time (a reference for how much the sweep rate matters)
    track_every_sweep: bool = True
    # What the robot knows (docs/navigation.md). Its map: "annotation", the permanent map of a mapping session of
    # the building, annotated by sogm annotate (sogm.navigation.prior_map), or "true", the simulator's static map
    # of this very session, moved furniture included. Its pose: "lidar", kiss-icp odometry corrected against that
    # map (sogm.navigation.localisation), or "true", the simulator's. The defaults are what a user's robot has;
    # map_source=true with pose_source=true is the ablation of a robot that knows its world exactly.
    map_source: str = "annotation"
    pose_source: str = "lidar"
    # sweeps (10 Hz) of the mapping session that map_source "annotation" annotates: 40 s of touring from the dock
    mapping_frames: int = 400
    # map_source "annotation": the lidar clears the map cells it keeps seeing through (furniture moved since the
    # mapping session; sogm.navigation.map_update). False keeps the prior map as it was annotated
    map_clearing: bool = True
    localisation: LocalisationConfig = field(default_factory=LocalisationConfig)
    # the path of a learned cost (a learned.json of `sogm learch train`) that the robot plans through instead of
    # the hand-set risk-to-cost mapping and planner weights; None: the hand-set cost. Navigation does not read the
    # file: the command builds its planner (sogm.learch.LearnedPlanner) and hands it to run_episode / run_many,
    # and this field records which cost the episodes used (config.json; with the file's sha256)
    cost: str | None = None

    def __post_init__(self):
        # multiples of the sim step are checked by run_episode, which knows the step
        positive = {"replan_period": self.replan_period, "time_limit": self.time_limit,
                    "goal_distance": self.goal_distance, "goal_tolerance": self.goal_tolerance,
                    "lookahead": self.lookahead, "accel_max": self.accel_max, "crowd_memory": self.crowd_memory}
        not_negative = {"latency": self.latency, "risk_margin": self.risk_margin,
                        "network_latency": 0.0 if self.network_latency is None else self.network_latency,
                        "crowd_route": self.crowd_route}
        bad = [f"{k} must be > 0, got {v}" for k, v in positive.items() if not v > 0]
        bad += [f"{k} must be >= 0, got {v}" for k, v in not_negative.items() if not v >= 0]
        if self.oracle_stride < 1:
            bad.append(f"oracle_stride must be >= 1, got {self.oracle_stride}")
        if not 0.0 <= self.inattentive <= 1.0:
            bad.append(f"inattentive must be a fraction in [0, 1], got {self.inattentive}")
        if self.crowd_behaviour not in BEHAVIOURS:
            bad.append(f"crowd_behaviour must be one of {', '.join(BEHAVIOURS)}, got {self.crowd_behaviour!r}")
        if self.map_source not in MAP_SOURCES:
            bad.append(f"map_source must be one of {', '.join(MAP_SOURCES)}, got {self.map_source!r}")
        if self.pose_source not in POSE_SOURCES:
            bad.append(f"pose_source must be one of {', '.join(POSE_SOURCES)}, got {self.pose_source!r}")
        if self.mapping_frames < 20:
            bad.append(f"mapping_frames must be >= 20 (2 s of mapping), got {self.mapping_frames}")
        if bad:
            raise SogmError("NavConfig: " + "; ".join(bad))
