"""Settings of the annotation pipeline. Defaults are physical quantities, not fitted to one scene."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class AnnotateConfig:
    # --- voxels ----------------------------------------------------------------------------------
    voxel: float = 0.1  # m, cell of the session occupancy statistics
    # --- ray tracing (per frame, polar range image) --------------------------------------------
    margin_abs: float = 0.12  # m, range noise + voxel centroid spread, cleared space stops this short of a hit
    margin_est_poses: float = 0.12  # m, added to margin_abs when the poses were estimated (odometry error)
    margin_bins: float = 2.0  # angular margin in azimuth bins (beam width, bin quantisation), times the range
    grazing_deg: float = 75.0  # surfaces seen at a larger incidence angle are never cleared
    # voxels whose neighbourhood fills a volume (smallest covariance eigenvalue over their sum above this; a surface
    # is ~0, a filled volume up to 1/3) have no incidence angle: a person's accumulated path, never a wall
    volume_spread: float = 0.1
    # such a voxel is dynamic when seen free in this share of its observations; with estimated poses in at least
    # volume_free_ratio_est_poses (pose error passes beams through porous clutter, chairs and carts, now and then)
    volume_free_ratio: float = 0.05
    volume_free_ratio_est_poses: float = 0.5
    min_range: float = 0.4  # m, returns closer than this (the robot itself) are ignored
    # estimated poses: kiss-icp starts each sweep from the robot's odometry (the session's odometry.txt, a bag's /tf
    # or /odom) where it has one, and bridges gaps in the stamps with it; False: from its own constant-velocity guess
    odometry_prior: bool = True
    # estimated poses: roll, pitch and height from the floor each sweep sees (sogm.annotate.level); for robots
    # that drive on one floor. False keeps the odometry's (ramps, several floors). Given poses are never changed.
    level_floor: bool = True
    # ray trace every k-th frame of a 10 Hz lidar (its frames are redundant), scaled with the rate (every 4th at
    # 20 Hz, every one at 5 Hz); all frames of a session shorter than 20 strides
    trace_stride: int = 2
    # --- ground ----------------------------------------------------------------------------------
    ground_cell: float = 0.5  # m, cell of the ground height grid
    ground_band: float = 0.12  # m, points of near-horizontal surfaces this close above the ground are ground
    ground_tight: float = 0.03  # m, any point this close above the ground is ground (2 range sigmas)
    ground_max_step: float = 0.25  # m, a cell higher than its neighbourhood by more is not ground (tables)
    ground_normal_deg: float = 20.0  # ground candidates have normals this close to vertical
    # --- classification ------------------------------------------------------------------------
    min_observations: int = 3  # free + occupied observations needed to decide a voxel
    dynamic_free_ratio: float = 0.05  # seen free in at least this share of its observations -> dynamic
    static_free_ratio: float = 0.02  # seen free in at most this share -> static (between: undecided)
    min_free: int = 2  # and at least this many free observations
    permanent_free_ratio: float = 0.5  # a map voxel seen free this often in another session is not permanent
    # Prior: building structure (walls, pillars, ceilings) is tall or long; a free-standing object lower
    # than furniture_height and smaller than furniture_extent is movable even if no session moved it.
    furniture_prior: bool = True
    furniture_height: float = 2.0  # m above the ground (door height)
    furniture_extent: float = 3.0  # m, bounding-box diagonal
    # --- sparse morphology (per frame, among points that are neither ground nor permanent) ------
    smooth_radius: float = 0.3  # m
    smooth_iterations: int = 2

    def to_dict(self) -> dict:
        return asdict(self)
