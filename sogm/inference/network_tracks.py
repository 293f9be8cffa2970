"""Tracked velocities where there are no labels: the tracker fed with what the network's own 3D head sees.

A run with grid.track_velocity reads the tracker's velocities of the current sweep's points. Training and
`sogm costmap` track a labelled session's points off its static map (sogm.labels.tracks); a live robot has no
labels for the sweep it just took, but the network classifies every input point before its 2D stage reads the
velocities (encode3d runs first). NetworkTracks feeds the same tracker, sweep by sweep, with the current sweep's
points that the 3D head calls movable or dynamic (in the tracker's height band), so a live node needs nothing
beyond its sweeps and poses.
"""

from __future__ import annotations

import numpy as np

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.labels.tracks import SweepTracker, sensor_velocity_grid
from sogm.tracking.perception import PerceptionConfig

OFF_MAP = (Label.MOVABLE, Label.DYNAMIC)  # what the training's tracks follow: everything but ground and structure


class NetworkTracks:
    """One tracker over a stream of sweeps (one per robot); see the module docstring."""

    def __init__(self, cfg: PerceptionConfig | None = None):
        self.tracker = SweepTracker(cfg)
        self.last: tuple[float, np.ndarray, np.ndarray] | None = None  # stamp, tracked xy and v (world)

    def update(self, points: np.ndarray, labels: np.ndarray, T_world_sensor: np.ndarray, stamp: float
               ) -> tuple[np.ndarray, np.ndarray]:
        """The current sweep's points (N, 3) in its sensor frame and their predicted Labels (N,) -> the tracked
        (xy (M, 2), v (M, 2)) in the world, as merge_frames takes them. A sweep seen before returns its tracks
        again (the tracker steps once per sweep)."""
        if self.last is not None and stamp <= self.last[0]:
            if stamp == self.last[0]:
                return self.last[1], self.last[2]
            raise SogmError(f"sweep at {stamp:.3f} s is older than the last one tracked ({self.last[0]:.3f} s)")
        cfg = self.tracker.cfg
        p = np.asarray(points, np.float64) @ T_world_sensor[:3, :3].T + T_world_sensor[:3, 3]
        keep = np.isin(labels, np.asarray(OFF_MAP, np.int64)) & (p[:, 2] > cfg.z_min) & (p[:, 2] < cfg.z_max)
        dt = stamp - self.last[0] if self.last is not None else 0.1
        xy = p[keep, :2]
        v = self.tracker.update(xy, dt)
        self.last = (stamp, xy, v)
        return xy, v

    def velocity_grid(self, points: np.ndarray, labels: np.ndarray, T_world_sensor: np.ndarray, stamp: float,
                      grid: GridConfig) -> np.ndarray:
        """update, as the (2, H, W) input grids of the sensor at T_world_sensor."""
        xy, v = self.update(points, labels, T_world_sensor, stamp)
        return sensor_velocity_grid(xy, v, T_world_sensor, grid)
