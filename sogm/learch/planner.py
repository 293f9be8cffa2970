"""The project's time-expanded planner with a per-state cost, and the cost of a given path under that cost.

StateCostPlanner subclasses sogm.planning.spatiotemporal.SpatiotemporalPlanner and replaces only its cell costs:
the per-state cost (K, h, w) of arriving at each cell at each planning step, positive, in seconds. The rest is
the parent's exact forward sweep: the per-metre cost (a fixed w_motion tie-break, not learned), the blocked cells
(the robot's disc on a lethal static cell) and the terminal cost-to-go / v_max beyond the horizon.

The planner keeps its own time term, w_time * dt at every state whose terminal is not 0 (not yet at the goal), as
the hand-set cost has it: without it, reaching the goal early costs the same as late, and a robot near its goal
dawdles. It is fixed, like the terminal: the learned cost prices what the states hold.

The terminal is the cost of the states beyond the horizon, which the learned cost never prices: the alternate
cost of the paper's invisible states. `local_terminal` computes one from an SOGM's static channel alone (for
demonstrations without a map): the risk-weighted path length to the goal on the grid, and beyond the grid's edge
the straight line (unknown space is assumed free).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from sogm.core.errors import SogmError
from sogm.planning.astar import grid_edges
from sogm.planning.spatiotemporal import BLOCKED_COST, PlannerConfig, SpatiotemporalPlanner, TimedPath


class StateCostPlanner(SpatiotemporalPlanner):
    """SpatiotemporalPlanner through a given per-state cost: `plan_states(cost, terminal, blocked)`."""

    def __init__(self, config: PlannerConfig | None = None, dl: float = 0.12):
        super().__init__(config, dl)
        self._given = None

    def plan_states(self, state_cost: np.ndarray, terminal: np.ndarray, blocked: np.ndarray | None = None,
                    per_metre: np.ndarray | None = None) -> TimedPath:
        """state_cost (K, h, w) > 0: the cost (s) of reaching cell (r, c) at step k + 1; terminal (h, w) m (inf
        allowed); blocked (h, w) bool. Plans from the centre cell; xy in metres with the centre at (0, 0)."""
        cfg = self.cfg
        state_cost = np.asarray(state_cost, np.float32)
        terminal = np.asarray(terminal, np.float32)
        if state_cost.ndim != 3 or state_cost.shape[0] != cfg.n_steps or state_cost.shape[1:] != terminal.shape:
            raise SogmError(f"per-state cost must be ({cfg.n_steps}, h, w) over a terminal (h, w), got "
                            f"{state_cost.shape} and {terminal.shape}")
        if not (np.isfinite(state_cost).all() and state_cost.min() > 0):
            raise SogmError("the per-state cost must be finite and positive")
        h, w = terminal.shape
        per_m = np.full((h, w), cfg.w_motion, np.float32) if per_metre is None else per_metre
        self._given = (state_cost, per_m)
        try:
            return self.plan(np.zeros((1, h, w), np.float32), terminal, None, None, blocked,
                             (-(w // 2) * self.dl, -(h // 2) * self.dl))
        finally:
            self._given = None

    def cell_costs(self, dynamic, static, blocked, terminal=None):
        if self._given is None:
            return super().cell_costs(dynamic, static, blocked, terminal)
        cell, per_m = self._given
        if terminal is not None:
            cell = cell + self.cfg.w_time * self.cfg.dt * (np.asarray(terminal) > 0).astype(np.float32)[None]
        if blocked is not None:
            cell = cell + BLOCKED_COST * np.asarray(blocked, np.float32)[None]
        return cell, per_m


def path_cost(state_cost: np.ndarray, cells: np.ndarray, inside: np.ndarray, xy: np.ndarray, terminal: np.ndarray,
              cfg: PlannerConfig, dl: float, outside_cost: float) -> float:
    """The planner's objective of a path given as lattice cells (K+1, 2), `inside` (K+1,) where it lies on the
    lattice, and its metric positions xy (K+1, 2) (centre (0, 0)): state costs (outside_cost off the lattice),
    w_motion per metre, the time term, and the terminal / v_max at its end (off the lattice: at the nearest lattice
    cell, plus the straight line from there). No blocked penalty: a demonstrated path was driven, so it was
    passable."""
    k = np.arange(1, len(cells))
    states = np.where(inside[1:], state_cost[k - 1, cells[1:, 0], cells[1:, 1]], outside_cost)
    states = states + cfg.w_time * cfg.dt * (terminal[cells[1:, 0], cells[1:, 1]] > 0)
    metres = float(np.hypot(*np.diff(xy, axis=0).T).sum())
    h = terminal.shape[0] // 2
    end = np.clip(cells[-1], 0, np.array(terminal.shape) - 1)
    beyond = float(np.hypot(*(xy[-1] - (end[::-1] - h) * dl)))
    return float(states.sum()) + cfg.w_motion * metres + (float(terminal[tuple(end)]) + beyond) / cfg.v_max


def local_terminal(static: np.ndarray, blocked: np.ndarray, goal_xy: np.ndarray, dl: float,
                   weight: float) -> np.ndarray:
    """(H, W) risk-weighted path length (m) from every cell of a robot-centred grid to goal_xy (robot frame, m):
    on the grid, each 8-connected move costs its length times 1 + weight * mean static risk (as
    sogm.planning.astar.cost_to_go); a goal beyond the grid is reached from the grid's edge in a straight line.
    inf where no path exists."""
    static = np.asarray(static, np.float64)
    h, w = static.shape
    blocked = np.asarray(blocked, bool).copy()
    gc, gr = np.rint(np.asarray(goal_xy, float) / dl).astype(int) + np.array([w // 2, h // 2])
    goal_inside = 0 <= gr < h and 0 <= gc < w
    if goal_inside:
        blocked[gr, gc] = False  # a goal next to a wall is still reachable (as in cost_to_go)
    src, dst, wts = grid_edges(static, blocked, dl, weight)
    if goal_inside:
        entry, cost = np.array([gr * w + gc]), np.zeros(1)
    else:  # every free cell of the grid's edge, then the straight line to the goal
        edge = np.zeros((h, w), bool)
        edge[[0, -1], :] = edge[:, [0, -1]] = True
        er, ec = np.nonzero(edge & ~blocked)
        entry = er * w + ec
        cost = np.hypot((ec - w // 2) * dl - goal_xy[0], (er - h // 2) * dl - goal_xy[1])
    virtual = h * w
    src += [entry, np.full(len(entry), virtual)]
    dst += [np.full(len(entry), virtual), entry]
    wts += [cost + 1e-9, cost + 1e-9]  # scipy drops explicit zeros
    graph = coo_matrix((np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))),
                       shape=(virtual + 1, virtual + 1))
    dist = dijkstra(graph.tocsr(), directed=True, indices=virtual)
    return np.maximum(dist[:virtual] - 1e-9, 0.0).reshape(h, w).astype(np.float32)


def sample_world_field(field: np.ndarray, origin: np.ndarray, resolution: float, centres: np.ndarray) -> np.ndarray:
    """A world raster (row = y; origin: xy of cell (0, 0)'s centre) at world points (..., 2), nearest cell;
    inf outside the raster (e.g. a global cost-to-go sampled on the robot's local grid)."""
    ij = np.rint((centres - origin) / resolution).astype(int)
    h, w = field.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    out = np.full(centres.shape[:-1], np.inf, np.float32)
    out[inside] = field[ij[inside][:, 1], ij[inside][:, 0]]
    return out
