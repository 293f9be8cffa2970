"""nav2-convention uint8 costmaps from risk maps, and their on-disk layout (npz + PNG).

Values (nav2_costmap_2d): 0 FREE ... 252 (risk * 252, rounded), 253 INSCRIBED (within the robot radius of a
lethal cell), 254 LETHAL (occupancy >= lethal_probability), 255 NO_INFORMATION (an optional unknown mask).

Layout of the npz written by `Nav2Costmap.save_npz` (see docs/costmap.md), every array C-contiguous:
    static_cost   uint8 (H, W)       layer read as the static costmap
    dynamic_cost  uint8 (T, H, W)    layer k is the dynamic cost at stamp + k * dt
    static_risk   float32 (H, W)     the same in [0, 1] before quantisation
    dynamic_risk  float32 (T, H, W)
    resolution    float64 ()         m per cell (0.12)
    origin        float64 (3,)       x, y, yaw of the outer corner of cell (0, 0) in `frame_id`
    origin_world  float64 (3,)       the same corner in the world frame (uses robot_pose)
    robot_pose    float64 (3,)       x, y, yaw of the robot frame in the world at `stamp`
    dt            float64 ()         s between dynamic layers
    stamp         float64 ()         s, time of layer 0
    frame_id      str ()             "base_link": the robot frame at `stamp` (fixed for all layers)
Row r of a layer is y index r, column c is x index c, so `cost.ravel()` (row-major, starting at the origin and
running along +x first) is exactly nav2_msgs/msg/Costmap.data with size_x = W, size_y = H; for a
nav_msgs/OccupancyGrid, map values first as nav2's costmap publisher does (sogm.costmap.ros_export.occupancy_values:
0 -> 0, 1..252 -> 1..98, 253 -> 99, 254 -> 100, 255 -> -1), which write_costmap_mcap does.
Where the grid is (the lidar-centred SOGM grid moved through the lidar's mount into the levelled base frame):
sogm.costmap.frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, save_npz
from sogm.costmap.risk import RiskMaps

FREE, MAX_NON_OBSTACLE, INSCRIBED, LETHAL, NO_INFORMATION = 0, 252, 253, 254, 255
FRAME_ID = "base_link"
_KEYS = ("static_cost", "dynamic_cost", "static_risk", "dynamic_risk", "resolution", "origin", "origin_world",
         "robot_pose", "dt", "stamp", "frame_id")


def disc_footprint(radius: float, dl: float) -> np.ndarray:
    """(K, K) bool disc of cells whose centres are within `radius` of the centre cell."""
    n = int(radius // dl)
    ax = np.arange(-n, n + 1) * dl
    return np.hypot(ax[:, None], ax[None, :]) <= radius + 1e-9


def risk_to_cost(risk: np.ndarray, occupancy: np.ndarray, lethal_probability: float, robot_radius: float,
                 dl: float, unknown: np.ndarray | None = None) -> np.ndarray:
    """uint8 nav2 costs, same shape as risk ((H, W) or (T, H, W)); occupancy gives the LETHAL cells."""
    cost = np.rint(np.clip(risk, 0.0, 1.0) * MAX_NON_OBSTACLE).astype(np.uint8)
    lethal = occupancy >= lethal_probability
    foot = disc_footprint(robot_radius, dl)
    foot = foot.reshape((1,) * (risk.ndim - 2) + foot.shape)
    inscribed = binary_dilation(lethal, structure=foot) & ~lethal
    cost[inscribed] = INSCRIBED
    cost[lethal] = LETHAL
    if unknown is not None:
        cost[np.broadcast_to(unknown, cost.shape)] = NO_INFORMATION
    return cost


def _compose(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * xy[0] - s * xy[1], pose[1] + s * xy[0] + c * xy[1], pose[2]])


@dataclass
class Nav2Costmap:
    """Quantised costmaps ready to publish; fields as in the module docstring."""

    static_cost: np.ndarray
    dynamic_cost: np.ndarray
    static_risk: np.ndarray
    dynamic_risk: np.ndarray
    resolution: float
    origin: np.ndarray
    robot_pose: np.ndarray
    dt: float
    stamp: float
    frame_id: str = FRAME_ID

    @property
    def origin_world(self) -> np.ndarray:
        return _compose(self.robot_pose, self.origin[:2])

    @classmethod
    def from_risk(cls, maps: RiskMaps, unknown: np.ndarray | None = None) -> "Nav2Costmap":
        """unknown: optional (H, W) bool mask of unobserved cells (NO_INFORMATION in every layer)."""
        c, dl = maps.config, maps.grid.dl
        static = risk_to_cost(maps.static, maps.static_occ, c.lethal_probability, c.robot_radius, dl, unknown)
        dynamic = risk_to_cost(maps.dynamic, maps.dynamic_occ, c.lethal_probability, c.robot_radius, dl, unknown)
        origin = np.array([*maps.origin(), 0.0])
        return cls(static, dynamic, maps.static, maps.dynamic, float(dl), origin, np.asarray(maps.pose, float),
                   float(maps.grid.dt), float(maps.stamp))

    def combined(self) -> np.ndarray:
        """(T, H, W) uint8 max(static, dynamic[t]); nav2's precedence 255 > 254 > 253 > costs holds under max."""
        return np.maximum(self.static_cost[None], self.dynamic_cost)

    def save_npz(self, path: str | Path) -> None:
        save_npz(path, static_cost=self.static_cost, dynamic_cost=self.dynamic_cost,
                 static_risk=self.static_risk.astype(np.float32), dynamic_risk=self.dynamic_risk.astype(np.float32),
                 resolution=np.float64(self.resolution), origin=self.origin.astype(np.float64),
                 origin_world=self.origin_world, robot_pose=self.robot_pose.astype(np.float64),
                 dt=np.float64(self.dt), stamp=np.float64(self.stamp), frame_id=np.array(self.frame_id))

    @classmethod
    def load_npz(cls, path: str | Path) -> "Nav2Costmap":
        path = Path(path)
        try:
            with np.load(path) as z:
                missing = [k for k in _KEYS if k not in z]
                if missing:
                    raise SogmError(f"not a sogm costmap, missing {', '.join(missing)}", path)
                d = {k: z[k] for k in _KEYS}
        except (OSError, ValueError) as e:
            raise SogmError(f"cannot read costmap npz: {e}", path) from None
        if d["static_cost"].dtype != np.uint8 or d["dynamic_cost"].shape[1:] != d["static_cost"].shape:
            raise SogmError("costmap layers have the wrong dtype or shape", path)
        return cls(d["static_cost"], d["dynamic_cost"], d["static_risk"], d["dynamic_risk"], float(d["resolution"]),
                   d["origin"], d["robot_pose"], float(d["dt"]), float(d["stamp"]), str(d["frame_id"]))

    def save_png(self, path: str | Path, times: tuple[float, ...] = (0.0, 1.0, 2.0, 3.0)) -> None:
        """Static cost, the max over time of dynamic cost, and dynamic cost at a few times; +y up, metres."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        h, w = self.static_cost.shape
        x0, y0 = self.origin[:2]
        extent = (x0, x0 + w * self.resolution, y0, y0 + h * self.resolution)
        panels = [("static cost", self.static_cost), ("dynamic cost, max over time", self.dynamic_cost.max(0))]
        for t in times:
            k = int(round(t / self.dt))
            if k < len(self.dynamic_cost):
                panels.append((f"dynamic cost t = {k * self.dt:.1f} s", self.dynamic_cost[k]))
        cols = 3
        rows = (len(panels) + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.8 * rows), squeeze=False)
        for ax, (title, img) in zip(axes.ravel(), panels):
            im = ax.imshow(img, origin="lower", extent=extent, cmap="magma", vmin=0, vmax=255,
                           interpolation="nearest")
            ax.plot(0, 0, "c^", ms=6)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        for ax in axes.ravel()[len(panels):]:
            ax.axis("off")
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="nav2 cost (253 inscribed, 254 lethal)")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=80, format="png")
        plt.close(fig)
