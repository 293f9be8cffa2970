"""Lidar localisation against the robot's map, at the lidar rate on the CPU: kiss-icp odometry, corrected every
few sweeps by registering the sweep to the map.

Every sweep:
1. **Motion prior.** The motion the robot commanded over the sweep (it knows what it asked its wheels for), with
   a seeded error as wheel odometry has (LocalisationConfig.speed_noise, turn_noise_deg). The simulated robot is
   holonomic and turns to face its motion between two sweeps, up to 180 degrees: kiss-icp's own constant-velocity
   guess would start its ICP that far off, out of its reach. The prior is only the ICP's start and the deskew.
2. **Deskew.** The simulated heading is constant within a sweep (it turns between sweeps), so each point is moved
   back along the sensor's own x axis by the commanded speed times its time to the sweep's end: the sweep as seen
   from where the sensor ends it, the pose the simulator reports after a step.
3. **Odometry.** kiss-icp (`kiss_icp.kiss_icp.KissICP`, configured as sogm.annotate.odometry configures it, with
   a coarser voxel: LocalisationConfig.odometry_voxel) registers the sweep to its local map from the prior.
4. **Map registration**, on the first sweep and every `map_every` sweeps after it: Open3D point-to-plane ICP
   (a Tukey kernel, as people and moved furniture are not in the map) of the sweep against the map's 3D points,
   started from the odometry's estimate. A registration that fits (fitness >= min_fitness) and moves the estimate
   less than max_correction m re-anchors the odometry in the map; others are dropped.

The estimate is planar: x, y and yaw from the lidar; height, roll and pitch are the mounting's (a robot on one
floor, as the annotation levels its poses), so that the tracker's height band stays on the floor. The initial
pose is the episode's known start (the robot is told where it starts, as at a dock); no global relocaliser.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sogm.annotate.odometry import kiss_config
from sogm.core.errors import SogmError


@dataclass(frozen=True)
class LocalisationConfig:
    # m, kiss-icp's map voxel: the 0.3 m the annotation derives for a 30 m lidar cost 70 ms a sweep on a core
    # (a 400-sweep mapping session's odometry), 1 m 15-25 ms; the episodes record the whole localisation's
    odometry_voxel: float = 1.0
    map_every: int = 5  # sweeps between scan-to-map registrations (0.5 s at 10 Hz); the first sweep is one
    map_voxel: float = 0.2  # m, the sweep and the map are downsampled to this for the registration
    map_distance: float = 0.6  # m, the farthest correspondence of the first ICP stage; the second takes a third
    map_range: float = 20.0  # m, sweep points farther than this are left out of the registration
    # at most this many of the sweep's (downsampled) points are registered: 3600 points cost 110 ms a registration in
    # an atrium, 1500 ~35 ms
    map_points: int = 1500
    min_fitness: float = 0.4  # share of the sweep's points matched by the second stage for a registration to count
    max_correction: float = 1.0  # m; a registration that moves the estimate farther is a wrong minimum
    # the commanded motion as wheel odometry: a speed error (a fraction of the speed) and a heading error (deg),
    # drawn per sweep; the lidar corrects them
    speed_noise: float = 0.05
    turn_noise_deg: float = 1.0

    def __post_init__(self):
        positive = {"odometry_voxel": self.odometry_voxel, "map_voxel": self.map_voxel,
                    "map_distance": self.map_distance, "map_range": self.map_range,
                    "max_correction": self.max_correction}
        bad = [f"localisation.{k} must be > 0, got {v}" for k, v in positive.items() if not v > 0]
        if self.map_every < 1 or self.map_points < 20:
            bad.append(f"localisation.map_every must be >= 1 and map_points >= 20, got {self.map_every}, "
                       f"{self.map_points}")
        if not 0.0 <= self.min_fitness <= 1.0:
            bad.append(f"localisation.min_fitness must be in [0, 1], got {self.min_fitness}")
        if self.speed_noise < 0 or self.turn_noise_deg < 0:
            bad.append("localisation.speed_noise and turn_noise_deg must be >= 0")
        if bad:
            raise SogmError("NavConfig: " + "; ".join(bad))


def planar_matrix(pose: np.ndarray, height: float) -> np.ndarray:
    """(4, 4) T_world_sensor of a planar pose (x, y, yaw) with the sensor `height` m above the floor."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = pose[0], pose[1], height
    return T


def planar_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a (4, 4) pose."""
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Planar poses: b (x, y, yaw) in a's frame -> in a's parent frame."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def inverse(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def settled(pose: np.ndarray) -> np.ndarray:
    """The pose rounded to a micrometre and a microradian. kiss-icp's and Open3D's parallel sums come out in
    another order from run to run, 1e-15 apart; through the closed loop that grew into episodes that ended a step
    apart. Rounded, two runs of an episode (in one process or in workers) give the same results."""
    return np.round(pose, 6)


def map_cloud(points: np.ndarray, voxel: float):
    """The map's 3D points as an Open3D cloud, downsampled to `voxel` m, with normals for point-to-plane ICP."""
    import open3d as o3d  # slow to import; the simulator has loaded it already

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=20))
    return pc


class LidarLocaliser:
    """The robot's pose in its map from its lidar (see the module doc). start: the known start (x, y, yaw);
    map_points (M, 3): the map's 3D points in the world frame; height: the sensor's above the floor; max_range
    and min_range: the lidar's (m); dt: s per sweep; seed: the wheel-odometry error's.

    pose (x, y, yaw) and T_world_sensor are the estimate; update() takes each sweep and the command the robot
    drove it with. ms: the CPU time of each update (the process's, so the same on a shared machine as on an idle
    one; one thread does the work); registrations / accepted: map registrations tried and kept."""

    def __init__(self, start: np.ndarray, map_points: np.ndarray, height: float, max_range: float,
                 min_range: float, dt: float, cfg: LocalisationConfig | None = None, seed: int = 0):
        from kiss_icp.kiss_icp import KissICP  # slow to import, and only localisation needs it

        self.cfg = cfg or LocalisationConfig()
        self.height, self.dt = float(height), float(dt)
        kiss = kiss_config(max_range, max(min_range, 0.4), deskew=False)
        kiss.mapping.voxel_size = float(self.cfg.odometry_voxel)
        self.odometry = KissICP(kiss)
        self.map = map_cloud(map_points, self.cfg.map_voxel)
        if len(self.map.points) < 10:
            raise SogmError(f"the robot's map has {len(self.map.points)} points: nothing to localise against")
        self.anchor = np.asarray(start, float).copy()  # the odometry frame's pose in the map
        self.pose = self.anchor.copy()
        self.rng = np.random.default_rng([int(seed), 0x10C])
        self.sweeps = 0
        self.registrations = self.accepted = 0
        self.ms: list[float] = []

    @property
    def T_world_sensor(self) -> np.ndarray:
        return planar_matrix(self.pose, self.height)

    @property
    def xy(self) -> np.ndarray:
        return self.pose[:2].copy()

    def prior(self, v_body: np.ndarray) -> tuple[np.ndarray, float]:
        """The commanded motion over one sweep, with the odometry error: (4, 4) from the last sweep's end to this
        one's in the last sensor frame, and the speed (m/s) along the new heading."""
        speed = float(np.hypot(*v_body))
        turn = float(np.arctan2(v_body[1], v_body[0])) if speed > 1e-3 else 0.0
        speed *= 1.0 + self.cfg.speed_noise * self.rng.standard_normal()
        turn += np.radians(self.cfg.turn_noise_deg) * self.rng.standard_normal()
        delta = planar_matrix(np.array([0.0, 0.0, turn]), 0.0)
        delta[:2, 3] = delta[:2, :2] @ np.array([speed * self.dt, 0.0])
        return delta, speed

    def update(self, points: np.ndarray, point_time: np.ndarray | None, v_body: np.ndarray) -> np.ndarray:
        """One sweep (sensor frame, each point at its own time, s after the sweep's start) driven at body velocity
        v_body (2,) -> the new pose estimate (x, y, yaw)."""
        t0 = time.process_time()
        delta, speed = self.prior(np.asarray(v_body, float))
        pts = np.asarray(points, np.float64)
        if point_time is not None and speed > 0:
            pts = pts.copy()
            pts[:, 0] -= speed * (self.dt - np.asarray(point_time, np.float64))
        self.odometry.last_delta = delta if self.sweeps else np.eye(4)
        self.odometry.register_frame(pts, np.zeros(0))
        self.pose = settled(compose(self.anchor, planar_pose(self.odometry.last_pose)))
        if self.sweeps % self.cfg.map_every == 0:
            self.register(pts)
        self.sweeps += 1
        self.ms.append(1e3 * (time.process_time() - t0))
        return self.pose.copy()

    def register(self, pts: np.ndarray) -> bool:
        """Scan-to-map ICP from the current estimate; re-anchors the odometry where it fits."""
        import open3d as o3d  # slow to import; the simulator has loaded it already

        reg = o3d.pipelines.registration
        cfg = self.cfg
        T = self.T_world_sensor
        world_z = pts[:, 2] + self.height
        keep = (np.hypot(pts[:, 0], pts[:, 1]) < cfg.map_range) & (world_z > 0.2)  # the floor is not in the map
        sweep = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[keep])).voxel_down_sample(cfg.map_voxel)
        if len(sweep.points) < 20:
            return False
        if len(sweep.points) > cfg.map_points:  # every k-th: spread over the sweep as the downsampling left it
            sweep = sweep.uniform_down_sample(int(np.ceil(len(sweep.points) / cfg.map_points)))
        self.registrations += 1
        loss = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=cfg.map_distance / 3))
        stop = reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=15)
        for dist in (cfg.map_distance, cfg.map_distance / 3):
            result = reg.registration_icp(sweep, self.map, dist, T, loss, stop)
            T = result.transformation
        pose = planar_pose(np.asarray(T))
        if result.fitness < cfg.min_fitness or np.hypot(*(pose[:2] - self.pose[:2])) > cfg.max_correction:
            return False
        self.accepted += 1
        self.anchor = compose(pose, inverse(planar_pose(self.odometry.last_pose)))
        self.pose = settled(pose)
        return True
