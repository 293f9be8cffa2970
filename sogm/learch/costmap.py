"""Learned cost maps (`sogm costmap --cost learned.json`): the learned per-state cost of an SOGM on the costmap grid,
written beside the hand-set costmaps of the same frame (npz + PNG).

Layout of costmap_<index>_learned.npz, every array C-contiguous:
    learned_cost   float32 (K, H, W)  s: the learned cost of reaching the cell at planner step k + 1, (k + 1) * dt
                                      after `stamp` (the planner's own units; a featureless state costs dt); nan
                                      where the grid is unknown (cells a turned mount left outside the SOGM)
    relative_cost  float32 (K, H, W)  learned_cost / dt = exp(log C): how many featureless states it is worth
    blocked        bool (H, W)        the robot's disc would touch a lethal static cell: the planner never enters
    step_t         float64 (K,)       s after `stamp` of each step
    dt             float64 ()         s between steps (the learned cost's PlannerConfig.dt)
    resolution, origin, origin_world, robot_pose, stamp, frame_id: those of the hand-set costmap of the same SOGM
                                      (sogm.costmap.nav2): the two grids are the same cells
    cost_file      str ()             the learned cost it came from
The cost covers the whole grid, not only the planner's lattice (what its horizon can reach), and is visible
everywhere: a costmap has no robot on the way to limit what is seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sogm.core.io import atomic_path, save_npz
from sogm.costmap.nav2 import Nav2Costmap
from sogm.learch.cost import LearnedCost, space_for


@dataclass
class LearnedCostmap:
    learned_cost: np.ndarray  # (K, H, W) s
    blocked: np.ndarray  # (H, W) bool
    dt: float
    like: Nav2Costmap  # the hand-set costmap of the same SOGM: its grid and frame
    cost_file: str = ""

    @classmethod
    def from_sogm(cls, cost: LearnedCost, sogm: np.ndarray, like: Nav2Costmap, unknown: np.ndarray | None = None,
                  cost_file: str = "") -> "LearnedCostmap":
        """sogm (T, 3, H, W) on the grid of `like` (the SOGM its hand-set costmap was made from); unknown: (H, W)
        cells outside the source SOGM (nan in every step)."""
        space = space_for(cost, sogm, like.resolution, half=sogm.shape[-1] // 2)
        dt = cost.planner.dt
        c = (dt * np.exp(cost.log_cost(space.features))).astype(np.float32)
        if unknown is not None:
            c[:, np.asarray(unknown, bool)] = np.nan
        return cls(c, space.blocked, dt, like, cost_file)

    @property
    def step_t(self) -> np.ndarray:
        return self.dt * np.arange(1, len(self.learned_cost) + 1)

    def save_npz(self, path: str | Path) -> None:
        cm = self.like
        save_npz(path, learned_cost=np.ascontiguousarray(self.learned_cost),
                 relative_cost=np.ascontiguousarray(self.learned_cost / np.float32(self.dt)),
                 blocked=np.ascontiguousarray(self.blocked), step_t=self.step_t, dt=np.float64(self.dt),
                 resolution=np.float64(cm.resolution), origin=cm.origin.astype(np.float64),
                 origin_world=cm.origin_world, robot_pose=cm.robot_pose.astype(np.float64),
                 stamp=np.float64(cm.stamp), frame_id=np.array(cm.frame_id), cost_file=np.array(self.cost_file))

    def save_png(self, path: str | Path, times: tuple[float, ...] = (0.3, 1.2, 2.4, 3.6)) -> None:
        """The cost relative to a featureless state (log colour scale), its max over the steps and at a few
        times; blocked cells white. +y up, metres, as Nav2Costmap.save_png."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import LogNorm

        rel = self.learned_cost / self.dt
        h, w = self.blocked.shape
        x0, y0 = self.like.origin[:2]
        res = self.like.resolution
        extent = (x0, x0 + w * res, y0, y0 + h * res)
        panels = [("learned cost, max over the steps", np.nanmax(rel, 0))]
        for t in times:
            k = int(round(t / self.dt)) - 1
            if 0 <= k < len(rel):
                panels.append((f"learned cost t = {(k + 1) * self.dt:.1f} s", rel[k]))
        finite = rel[np.isfinite(rel)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (1.0, 1.0)
        norm = LogNorm(lo, max(hi, lo * 1.01))
        cmap = plt.get_cmap("magma").with_extremes(bad=(0.45, 0.45, 0.45))
        fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.8), squeeze=False)
        for ax, (title, img) in zip(axes.ravel(), panels):
            im = ax.imshow(np.ma.masked_invalid(img), origin="lower", extent=extent, cmap=cmap, norm=norm,
                           interpolation="nearest")
            ax.imshow(np.where(self.blocked, 1.0, np.nan), origin="lower", extent=extent, cmap="gray", vmin=0,
                      vmax=1, interpolation="nearest")
            ax.plot(0, 0, "c^", ms=6)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("x (m)")
        axes[0, 0].set_ylabel("y (m)")
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="x a featureless state's cost (white: blocked)")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=80, format="png")
        plt.close(fig)
