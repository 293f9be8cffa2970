"""EnvConfig: everything an environment (and so a trained policy) depends on, saved beside each policy as json.

The robot. The thesis drives a Clearpath Jackal by its linear and angular velocity. Its limits, from Clearpath's
jackal_control package (config/control.yaml: 2.0 m/s and 20 m/s^2 linear, 4.0 rad/s and 25 rad/s^2 angular),
are JACKAL below. By default the linear speed and acceleration are capped at `sogm nav`'s 1.0 m/s and 2.0 m/s^2,
so that a policy and the planners meet the same crowds at the same speed (--set robot.v_max=2.0 for the
Jackal's own). drive "holonomic" is `sogm nav`'s disc instead: a velocity in any direction, the heading along it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sogm.core.errors import SogmError
from sogm.navigation.config import CROWD_LEVELS, NavConfig
from sogm.planning.spatiotemporal import PlannerConfig
from sogm.rl.raycast import SCAN_GEOMETRIES
from sogm.simulator import ROBOT_RADIUS

# Clearpath Jackal, jackal_control/config/control.yaml (jackal_velocity_controller limits)
JACKAL = {"v_max": 2.0, "a_max": 20.0, "w_max": 4.0, "alpha_max": 25.0}
DRIVES = ("diff", "holonomic")
FORECASTS = ("none", "linear", "oracle")


@dataclass(frozen=True)
class RobotConfig:
    drive: str = "diff"
    v_max: float = PlannerConfig.v_max  # m/s, sogm nav's 1.0; a Jackal: 2.0
    v_min: float = -0.5  # m/s, reversing (diff drive)
    a_max: float = NavConfig.accel_max  # m/s^2, sogm nav's 2.0; a Jackal: 20
    w_max: float = JACKAL["w_max"]  # rad/s
    alpha_max: float = JACKAL["alpha_max"]  # rad/s^2
    radius: float = ROBOT_RADIUS  # m, the disc collisions are judged on


@dataclass(frozen=True)
class ScanConfig:
    beams: int = 360
    max_range: float = 8.0  # m; beams that hit nothing read this
    geometry: str = "footprint"  # raycast.py: "footprint" (what blocks) or "slice" (the world cut at the lidar)


@dataclass(frozen=True)
class ForecastConfig:
    """The optional forecast observation: an egocentric grid (x forward) per horizon, 1 where a person will be.
    "linear": the people the scan sees now, moved on at their present velocity (LinSOGM with a perfect tracker);
    "oracle": everyone's true future (GtSOGM: the crowd rolled forward, the robot held at its velocity)."""

    source: str = "none"
    horizons: tuple = (1.0, 2.0, 3.0)  # s ahead
    cells: int = 16  # per side
    resolution: float = 0.5  # m per cell


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms (sogm.rl.rewards; 0 switches a term off). The defaults are the thesis's
    hand-crafted reward: progress to the goal, a penalty under a minimum lidar distance, a goal bonus and a penalty
    for standing still, with a collision penalty because collisions end episodes here. The thesis gives the form
    (its eq. 14), not the weights: these are ours."""

    progress: float = 1.0  # per m of distance to the goal gained
    proximity: float = 1.0  # times the fraction of beams under proximity_range
    proximity_range: float = 0.5  # m from the robot's centre (0.2 m from its disc)
    goal: float = 10.0
    collision: float = 10.0
    still: float = 0.05  # per step slower than still_speed (and turning slower than 0.1 rad/s)
    still_speed: float = 0.05  # m/s
    time: float = 0.0  # per step
    social: float = 0.0  # per step, times how far the nearest person is inside social_distance (fraction)
    social_distance: float = 0.5  # m between the robot's disc and a person's


@dataclass(frozen=True)
class EnvConfig:
    robot: RobotConfig = field(default_factory=RobotConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    forecast: ForecastConfig = field(default_factory=ForecastConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # the episodes: sogm nav's (sogm.navigation.runner.episode_plan), seeds disjoint from its choice (0-203) and
    # test (10000 on) ranges
    seed: int = 1000
    episodes: int = 400
    crowds: tuple = CROWD_LEVELS
    time_limit: float = NavConfig.time_limit  # s
    goal_distance: float = NavConfig.goal_distance  # m of path
    goal_tolerance: float = NavConfig.goal_tolerance  # m
    inattentive: float = NavConfig.inattentive
    preset: str = NavConfig.preset  # the lidar, for the scan's height in "slice" geometry
    risk_margin: float = NavConfig.risk_margin  # m: a person this close to the disc makes a risky step (measured)
    terminate_on_collision: bool = True  # False: a collision is counted, and the robot goes on (evaluation)
    cache: int = 24  # episodes (worlds, crowds) each environment keeps in memory
    new_world: float = 0.3  # probability that a reset builds an episode not in the cache

    def __post_init__(self):
        r, s, f = self.robot, self.scan, self.forecast
        bad = []
        if r.drive not in DRIVES:
            bad.append(f"robot.drive must be one of {', '.join(DRIVES)}, got {r.drive!r}")
        for name in ("v_max", "a_max", "w_max", "alpha_max", "radius"):
            if not getattr(r, name) > 0:
                bad.append(f"robot.{name} must be > 0, got {getattr(r, name)}")
        if not -r.v_max <= r.v_min <= 0:
            bad.append(f"robot.v_min must be within [-v_max, 0], got {r.v_min}")
        if s.beams < 4 or s.max_range <= 0 or s.geometry not in SCAN_GEOMETRIES:
            bad.append(f"scan needs beams >= 4, max_range > 0 and geometry in {SCAN_GEOMETRIES}, got {s}")
        if f.source not in FORECASTS or f.cells < 2 or f.resolution <= 0 or not f.horizons:
            bad.append(f"forecast needs source in {FORECASTS}, cells >= 2, resolution > 0, horizons, got {f}")
        elif not all(h > 0 for h in f.horizons):
            bad.append(f"forecast.horizons must be > 0 s ahead, got {f.horizons}")
        if any(w < 0 for w in vars(self.reward).values()):
            bad.append(f"reward weights and ranges must be >= 0, got {self.reward}")
        if self.episodes < 1 or self.cache < 1 or not 0 <= self.new_world <= 1 or self.time_limit <= 0:
            bad.append("episodes and cache must be >= 1, new_world in [0, 1], time_limit > 0")
        if self.risk_margin < 0:
            bad.append(f"risk_margin must be >= 0, got {self.risk_margin}")
        if not set(c.upper() for c in self.crowds) <= set(CROWD_LEVELS) or not self.crowds:
            bad.append(f"crowds must be among {', '.join(CROWD_LEVELS)}, got {self.crowds}")
        if bad:
            raise SogmError("EnvConfig: " + "; ".join(bad))
