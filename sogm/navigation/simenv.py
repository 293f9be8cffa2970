"""The navigation episode's view of `sogm.simulator.Simulation`: a start, a goal across the
building, the static map the robot navigates with, and (for the GtSOGM oracle only) the true future.

The simulator is stepped with drive="xy": the robot is a holonomic disc commanded by a world velocity
(vx, vy); its heading follows the direction of motion.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_dilation

from sogm.costmap.nav2 import disc_footprint
from sogm.planning.astar import cost_to_go
from sogm.simulator import ROBOT_RADIUS, Simulation
from sogm.tracking.perception import StaticMap

# Bumped whenever a seed's episode changes (its world, start or goal), so that run_many does not resume a folder of
# episodes of another version. 2: goals measured along paths the robot fits through
EPISODE_VERSION = 2
CLEARANCE_MARGIN = 0.05  # m kept between the robot disc and a wall by every path the robot plans


class NavSim:
    """One episode's world. goal_distance: the goal is the free point whose path distance from the start, along
    paths the robot's disc fits through, is nearest to this (m); the robot starts where the simulator puts it
    (at least 0.3 m clear of the walls).
    inattentive: the fraction of people who do not avoid the robot."""

    def __init__(self, seed: int, crowd: str = "MEDIUM", preset: str = "vlp32", session_index: int = 1,
                 goal_distance: float = 11.0, map_resolution: float = 0.12, inattentive: float = 0.0):
        self.sim = Simulation(seed=seed, preset=preset, crowd=crowd, session_index=session_index, drive="xy",
                              inattentive=inattentive)
        self.seed, self.crowd_level = seed, str(crowd).upper()
        occ, origin = self.sim.occupancy_grid(map_resolution)
        self.static_map = StaticMap(occ, origin, map_resolution)
        self.robot_radius = ROBOT_RADIUS
        self.dt = self.sim.dt
        # cells the robot's centre must not enter: the map grown by its radius and the margin
        self.robot_blocked = binary_dilation(occ, structure=disc_footprint(ROBOT_RADIUS + CLEARANCE_MARGIN,
                                                                           map_resolution))
        self.goal = self._pick_goal(goal_distance)

    def _pick_goal(self, distance: float) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 0x60A1])
        cands = self.sim.world.sample_free(rng, 48, inflate=self.robot_radius + 0.4, min_sep=0.5)
        m = self.static_map
        start = self.xy
        cell = np.rint((start - m.origin) / m.resolution).astype(int)[::-1]
        # distances along paths the robot's disc fits through: measured through narrower gaps, a goal 9 m away
        # can be 11.6 m for the robot (episode 105 HIGH)
        field = cost_to_go(np.zeros(m.occupied.shape), cell, self.robot_blocked, m.resolution, weight=0.0)
        ij = np.rint((cands - m.origin) / m.resolution).astype(int)
        d = field[ij[:, 1], ij[:, 0]]
        d = np.where(np.isfinite(d), d, 1e9)
        return cands[int(np.argmin(np.abs(d - distance)))]

    # ---- state ----------------------------------------------------------------------------
    @property
    def T_world_sensor(self) -> np.ndarray:
        return self.sim.robot_pose

    @property
    def xy(self) -> np.ndarray:
        return self.sim.robot_pose[:2, 3].copy()

    @property
    def pose(self) -> np.ndarray:
        """(x, y, yaw) of the robot."""
        T = self.sim.robot_pose
        return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])

    @property
    def time(self) -> float:
        return self.sim.time

    def people(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.sim.agents()
        return a["xy"], a["radius"]

    def person_gaps(self) -> np.ndarray:
        """(A,) gap (m) between the robot disc and each person; negative in contact."""
        xy, r = self.people()
        return np.hypot(*(xy - self.xy).T) - r - self.robot_radius

    def person_clearance(self) -> float:
        """Gap (m) between the robot disc and the nearest person (inf without people)."""
        return float(self.person_gaps().min(initial=np.inf))

    def static_clearance(self) -> float:
        return float(self.sim.world.clearance(self.xy[None])[0]) - self.robot_radius

    def step(self, velocity: np.ndarray, render: bool):
        return self.sim.step((float(velocity[0]), float(velocity[1])), render=render)

    # ---- the oracle -----------------------------------------------------------------------
    def true_future(self, n_steps: int, robot_xy: np.ndarray | None, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(n_steps, A, 2) people positions over the next n_steps sim steps (step 0 = now) and (A,) radii,
        by rolling the crowd forward with the robot on `robot_xy` (n_steps, 2) and then restoring it exactly.
        robot_xy None: the robot is taken out of the rollout (parked far beyond anyone's sight).

        stride > 1 rolls the crowd with `stride` sim steps per ORCA step (the same model at a coarser step,
        linearly interpolated back to the sim step) to cut the oracle's cost; stride 1 is exact.
        The crowd is restored with its own snapshot()/restore(), so the live episode is untouched."""
        crowd = self.sim.crowd
        if crowd.n == 0:
            return np.zeros((n_steps, 0, 2)), np.zeros(0)
        if robot_xy is None:
            robot_xy = np.full((n_steps, 2), 1e6)
        snap = crowd.snapshot()
        knots = list(range(0, n_steps, stride))
        if knots[-1] != n_steps - 1:
            knots.append(n_steps - 1)
        out = [crowd.state.xy.copy()]
        dt0 = crowd.dt
        try:
            for a, b in zip(knots[:-1], knots[1:]):
                crowd.set_time_step((b - a) * dt0)
                vel = (robot_xy[b] - robot_xy[a]) / crowd.dt
                out.append(crowd.step(robot_xy[a], vel).xy.copy())
        finally:
            crowd.restore(snap)  # also resets dt and the ORCA time step
        at_knots = np.stack(out)  # (len(knots), A, 2)
        knots = np.array(knots)
        seg = np.clip(np.searchsorted(knots, np.arange(n_steps), side="right") - 1, 0, len(knots) - 2)
        w = ((np.arange(n_steps) - knots[seg]) / (knots[seg + 1] - knots[seg]))[:, None, None]
        future = (1 - w) * at_knots[seg] + w * at_knots[seg + 1]
        return future, crowd.radius.copy()
