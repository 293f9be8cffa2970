"""The forecast observation: an egocentric grid (robot frame, x forward, the robot at the centre) per horizon,
1 in the cells a person's disc will cover then.

    linear   the people the scan sees now (some beam's nearest hit), moved on at their present velocity: LinSOGM
             with a tracker that is never wrong about who it sees
    oracle   every person's true future, the crowd rolled forward by the simulator with the robot held at its
             present velocity (GtSOGM); ORCA steps of 1 s (NavSim.true_future's stride), ~3 crowd steps a call
"""

from __future__ import annotations

import numpy as np

from sogm.rl.config import ForecastConfig
from sogm.tracking.perception import yaw_rotation

ORACLE_STRIDE = 10  # sim steps per ORCA step in the oracle's rollout


def grid_centres(cfg: ForecastConfig) -> np.ndarray:
    """(G * G, 2) cell centres in the robot frame, row-major with rows along y."""
    c = (np.arange(cfg.cells) - (cfg.cells - 1) / 2) * cfg.resolution
    gy, gx = np.meshgrid(c, c, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


def draw(centres: np.ndarray, cfg: ForecastConfig, pose: np.ndarray, futures: np.ndarray,
         radius: np.ndarray) -> np.ndarray:
    """(H, G, G) float32 occupancy from futures (H, A, 2) world positions of people with radii (A,)."""
    out = np.zeros((len(cfg.horizons), cfg.cells * cfg.cells), np.float32)
    if futures.shape[1] == 0:
        return out.reshape(len(cfg.horizons), cfg.cells, cfg.cells)
    rot = yaw_rotation(pose[2])
    local = (futures - pose[:2]) @ rot  # world -> robot frame: R^T p, as row vectors
    reach = radius + 0.5 * cfg.resolution  # a disc covers a cell it overlaps (within half a cell of its centre)
    for h in range(len(cfg.horizons)):
        d = np.hypot(centres[:, None, 0] - local[h, None, :, 0], centres[:, None, 1] - local[h, None, :, 1])
        out[h] = (d <= reach[None]).any(1)
    return out.reshape(len(cfg.horizons), cfg.cells, cfg.cells)


def linear_futures(cfg: ForecastConfig, xy: np.ndarray, vel: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(H, A', 2) the seen people (indices `seen`) moved on at their velocity."""
    t = np.asarray(cfg.horizons, float)[:, None, None]
    return xy[seen][None] + t * vel[seen][None]


def oracle_futures(cfg: ForecastConfig, nav, robot_xy: np.ndarray, robot_velocity: np.ndarray, dt: float
                   ) -> np.ndarray:
    """(H, A, 2) everyone's true future (NavSim.true_future), the robot driving on from robot_xy at its present
    world velocity."""
    steps = np.rint(np.asarray(cfg.horizons) / dt).astype(int)
    n = int(steps.max()) + 1
    robot = robot_xy[None] + np.arange(n)[:, None] * dt * robot_velocity[None]
    future, _ = nav.true_future(n, robot, ORACLE_STRIDE)
    return future[steps]
