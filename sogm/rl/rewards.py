"""The reward terms: small functions of what one environment step saw (StepState), each weighted by a field of
RewardConfig. The reward of a step is the sum of the weighted terms, and NavEnv sums each term over the episode
(info["reward_terms"] at its end): Eureka's per-term statistics, which the reward search records.

    progress   d(goal) before the step - after it (m): the thesis's alpha (d_t - d_t+1)
    proximity  - the fraction of beams shorter than proximity_range: the thesis's beta sum I(l_i < threshold),
               as a fraction so that its weight means the same for any number of beams
    goal       1 on reaching the goal: the thesis's gamma I(goal reached)
    collision  - 1 on touching a person or an obstacle (the episode ends there in training)
    still      - 1 when the command is to stand still: the thesis's delta I(v' > 0 or w' > 0), as a penalty so that
               an episode is not worth more for lasting longer
    time       - 1 per step
    social     - how far the nearest person is inside social_distance, as a fraction of it (Eureka's social norm)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sogm.rl.config import RewardConfig

TERMS = ("progress", "proximity", "goal", "collision", "still", "time", "social")
TURN_STILL = 0.1  # rad/s: turning slower than this counts as standing still


@dataclass
class StepState:
    goal_before: float  # m to the goal before the step
    goal_after: float
    scan: np.ndarray  # (B,) m
    reached: bool
    collided: bool
    command: np.ndarray  # (2,) the commanded velocity: (v, w) or the holonomic (vx, vy)
    holonomic: bool
    person_gap: float  # m between the robot's disc and the nearest person's (inf without people)


def progress(s: StepState, cfg: RewardConfig) -> float:
    return s.goal_before - s.goal_after


def proximity(s: StepState, cfg: RewardConfig) -> float:
    return -float(np.mean(s.scan < cfg.proximity_range))


def goal(s: StepState, cfg: RewardConfig) -> float:
    return float(s.reached)


def collision(s: StepState, cfg: RewardConfig) -> float:
    return -float(s.collided)


def still(s: StepState, cfg: RewardConfig) -> float:
    if s.holonomic:
        return -float(np.hypot(*s.command) < cfg.still_speed)
    return -float(abs(s.command[0]) < cfg.still_speed and abs(s.command[1]) < TURN_STILL)


def time(s: StepState, cfg: RewardConfig) -> float:
    return -1.0


def social(s: StepState, cfg: RewardConfig) -> float:
    if cfg.social_distance <= 0 or not np.isfinite(s.person_gap):
        return 0.0
    return -float(np.clip((cfg.social_distance - s.person_gap) / cfg.social_distance, 0.0, 1.0))


FUNCTIONS = {"progress": progress, "proximity": proximity, "goal": goal, "collision": collision, "still": still,
             "time": time, "social": social}


def reward_terms(s: StepState, cfg: RewardConfig) -> dict[str, float]:
    """Each term's weighted contribution to the step's reward (their sum is the reward); terms weighted 0 give 0."""
    return {name: getattr(cfg, name) * FUNCTIONS[name](s, cfg) if getattr(cfg, name) else 0.0 for name in TERMS}
