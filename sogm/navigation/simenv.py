"""The navigation episode's view of `sogm.simulator.Simulation`: a start, a goal across the
building, the static map the robot navigates with, the pose it believes it has, and (for the GtSOGM oracle only)
the true future.

The simulator is stepped with drive="xy": the robot is a holonomic disc commanded by a world velocity
(vx, vy); its heading follows the direction of motion.

Two worlds meet here. The true one: `true_map` (the simulator's static occupancy of this session), `true_pose`,
`true_xy`, what collisions, contacts and success are judged on. The robot's: `static_map` and `robot_blocked`
(its map: the true one unless `use_map` gave it another, e.g. sogm.navigation.prior_map's), and `pose`, `xy`,
`T_world_sensor` (the true ones unless `use_localiser` gave it a lidar localiser). With a localiser the robot's
world velocity command is driven as a real robot drives it, in its body frame: a yaw error turns the true motion.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_dilation

from sogm.costmap.nav2 import disc_footprint
from sogm.planning.astar import cost_to_go
from sogm.simulator import ROBOT_RADIUS, Simulation
from sogm.tracking.perception import StaticMap, yaw_rotation

# Bumped whenever a seed's episode changes (its world, start, goal or what the robot knows), so that run_many does
# not resume a folder of episodes of another version. 2: goals measured along paths the robot fits through.
# 3: the robot's map and pose are its own by default (NavConfig.map_source, pose_source)
EPISODE_VERSION = 3
CLEARANCE_MARGIN = 0.05  # m kept between the robot disc and a wall by every path the robot plans


def blocked_cells(static_map: StaticMap) -> np.ndarray:
    """The cells the robot's centre must not enter: the map grown by its radius and the clearance margin."""
    return binary_dilation(static_map.occupied, structure=disc_footprint(ROBOT_RADIUS + CLEARANCE_MARGIN,
                                                                         static_map.resolution))


class NavSim:
    """One episode's world. goal_distance: the goal is the free point whose path distance from the start, along
    paths the robot's disc fits through, is nearest to this (m); the robot starts where the simulator puts it
    (at least 0.3 m clear of the walls).
    inattentive: the fraction of people who do not avoid the robot. crowd_behaviour: "random" goals or the
    building's routines ("intent"; sogm.simulator.simulation)."""

    def __init__(self, seed: int, crowd: str = "MEDIUM", preset: str = "vlp32", session_index: int = 1,
                 goal_distance: float = 11.0, map_resolution: float = 0.12, inattentive: float = 0.0,
                 crowd_behaviour: str = "random"):
        self.sim = Simulation(seed=seed, preset=preset, crowd=crowd, session_index=session_index, drive="xy",
                              inattentive=inattentive, crowd_behaviour=crowd_behaviour)
        self.seed, self.crowd_level = seed, str(crowd).upper()
        occ, origin = self.sim.occupancy_grid(map_resolution)
        self.true_map = StaticMap(occ, origin, map_resolution)
        self.robot_radius = ROBOT_RADIUS
        self.dt = self.sim.dt
        self.true_blocked = blocked_cells(self.true_map)
        self.static_map, self.robot_blocked = self.true_map, self.true_blocked  # the robot's: use_map
        self.localiser = None  # use_localiser
        self.map_voxels = None  # use_map
        self.goal = self._pick_goal(goal_distance)

    def use_map(self, static_map: StaticMap, voxels: np.ndarray | None = None) -> None:
        """The robot navigates with this map from now on (the episode's start and goal stay the true map's).
        voxels: the heights of what in it may have moved (PriorMap.movable_voxels), for the navigator to clear what
        has gone since."""
        self.static_map, self.robot_blocked = static_map, blocked_cells(static_map)
        if voxels is not None:
            self.map_voxels = voxels

    def use_localiser(self, localiser) -> None:
        """The robot's pose comes from this localiser (sogm.navigation.localisation.LidarLocaliser) from now on:
        every step renders a sweep for it."""
        self.localiser = localiser

    def _pick_goal(self, distance: float) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 0x60A1])
        cands = self.sim.world.sample_free(rng, 48, inflate=self.robot_radius + 0.4, min_sep=0.5)
        m = self.true_map
        start = self.true_xy
        cell = np.rint((start - m.origin) / m.resolution).astype(int)[::-1]
        # distances along paths the robot's disc fits through: measured through narrower gaps, a goal 9 m away
        # can be 11.6 m for the robot (episode 105 HIGH)
        field = cost_to_go(np.zeros(m.occupied.shape), cell, self.true_blocked, m.resolution, weight=0.0)
        ij = np.rint((cands - m.origin) / m.resolution).astype(int)
        d = field[ij[:, 1], ij[:, 0]]
        d = np.where(np.isfinite(d), d, 1e9)
        return cands[int(np.argmin(np.abs(d - distance)))]

    # ---- state: what the robot believes ----------------------------------------------------
    @property
    def T_world_sensor(self) -> np.ndarray:
        return self.sim.robot_pose if self.localiser is None else self.localiser.T_world_sensor

    @property
    def xy(self) -> np.ndarray:
        return self.true_xy if self.localiser is None else self.localiser.xy

    @property
    def pose(self) -> np.ndarray:
        """(x, y, yaw) of the robot, as it believes it."""
        return self.true_pose if self.localiser is None else self.localiser.pose.copy()

    # ---- state: the truth ---------------------------------------------------------------------
    @property
    def true_xy(self) -> np.ndarray:
        return self.sim.robot_pose[:2, 3].copy()

    @property
    def true_pose(self) -> np.ndarray:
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
        return np.hypot(*(xy - self.true_xy).T) - r - self.robot_radius

    def person_clearance(self) -> float:
        """Gap (m) between the robot disc and the nearest person (inf without people)."""
        return float(self.person_gaps().min(initial=np.inf))

    def static_clearance(self) -> float:
        return float(self.sim.world.clearance(self.true_xy[None])[0]) - self.robot_radius

    def step(self, velocity: np.ndarray, render: bool):
        """Drive the world velocity (vx, vy) the robot commands for one sim step; the sweep, where `render`.

        With a localiser, the command is the robot's, in the world it believes: it drives it in its body frame
        (the believed yaw turns it there), which the true yaw turns back into the world; the localiser then reads
        the step's sweep (rendered whatever `render` says) and the body velocity."""
        if self.localiser is None:
            return self.sim.step((float(velocity[0]), float(velocity[1])), render=render)
        body = yaw_rotation(self.localiser.pose[2]).T @ np.asarray(velocity, float)
        world = yaw_rotation(self.true_pose[2]) @ body
        frame = self.sim.step((float(world[0]), float(world[1])), render=True)
        self.localiser.update(frame.points, frame.time, body)
        return frame if render else None

    def pose_error(self) -> tuple[float, float]:
        """(m, rad) the distance from the believed position to the true one, and the yaw error's magnitude."""
        est, true = self.pose, self.true_pose
        return float(np.hypot(*(est[:2] - true[:2]))), float(abs((est[2] - true[2] + np.pi) % (2 * np.pi) - np.pi))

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
