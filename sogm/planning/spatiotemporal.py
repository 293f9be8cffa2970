"""Time-expanded shortest paths through a spatiotemporal risk map for a circular robot with a speed limit.

The lattice: space = the costmap cells (dl), time = planning steps of `dt` up to `horizon`. From a cell, one step
moves by any integer offset (dr, dc) with |offset| * dl <= v_max * dt (waiting included), so every lattice path
respects the speed limit. The robot's disc enters through `blocked` (cells within robot_radius of a static
obstacle; pass a dilated mask) and through the dynamic risk, maximised over the disc around each cell.

Objective, in seconds:
    sum over steps k of   w_risk * dt * dyn_k[cell_{k+1}]                      (time spent near people)
                        + |move| * (w_motion + w_static * static[cell_{k+1}] / v_max)   (metres near walls)
                        + w_time * dt * [terminal(cell_{k+1}) > 0]                   (time not yet at the goal)
    + terminal(cell_K) / v_max
where dyn_k is the dynamic risk averaged over the SOGM layers in (k dt, (k+1) dt], then maximised over the robot
disc, and terminal is the remaining static path cost in metres, e.g. sogm.planning.astar.cost_to_go with
weight = w_static (each metre costs 1 + w_static * static risk). The static part is charged per metre in both
terms, so driving along a corridor is always rewarded by its progress and never outweighed by its walls.
Time costs only until the goal is reached (terminal 0): far from the goal every path pays it at every step and
the terminal term rewards progress; once the goal is within reach, arriving early is cheaper. Without it every
path that reaches the goal within the horizon cost the same, ties went to waiting first, and a robot replanning
near its goal waited there forever.

Because time only moves forward, the time-expanded graph is a DAG: A* or Dijkstra on it reduces to one exact
forward sweep per time layer, vectorised over all cells and moves (M x H x W per layer). The tests check the
sweep against a plain heap Dijkstra on the same time-expanded graph (`heap_dijkstra`).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter

from sogm.core.errors import SogmError

BLOCKED_COST = 1e4  # finite so that a robot already inside an obstacle still gets a way out


@dataclass(frozen=True)
class PlannerConfig:
    v_max: float = 1.0  # m/s
    dt: float = 0.3  # s per planning step
    horizon: float = 3.9  # s, at most the SOGM horizon
    w_risk: float = 10.0  # s of delay worth 1 s spent at risk 1
    robot_radius: float = 0.3  # m: a cell's risk is the max over the robot disc centred there
    w_motion: float = 0.02  # s per m moved, prefers standing still among equal options
    w_static: float = 4.0  # extra cost per metre at static risk 1 (also the weight of the terminal cost_to_go)
    w_time: float = 1.0  # s per s spent away from the goal
    map_dt: float = 0.1  # s between risk layers

    def __post_init__(self):
        if self.v_max <= 0 or self.dt <= 0 or self.horizon < self.dt:
            raise SogmError(f"PlannerConfig needs v_max > 0, dt > 0 and horizon >= dt, got {self}")
        if abs(self.dt / self.map_dt - round(self.dt / self.map_dt)) > 1e-6:
            raise SogmError(f"PlannerConfig.dt ({self.dt}) must be a multiple of map_dt ({self.map_dt})")

    @property
    def n_steps(self) -> int:
        return int(self.horizon / self.dt + 1e-9)


def move_set(v_max: float, dt: float, dl: float) -> np.ndarray:
    """(M, 2) int offsets (dr, dc) reachable in one step, (0, 0) first."""
    n = int(v_max * dt / dl + 1e-9)
    r, c = np.mgrid[-n:n + 1, -n:n + 1]
    ok = np.hypot(r, c) * dl <= v_max * dt + 1e-9
    moves = np.stack([r[ok], c[ok]], 1)
    order = np.argsort(np.hypot(moves[:, 0], moves[:, 1]), kind="stable")
    return moves[order]


@dataclass
class TimedPath:
    """A plan in the costmap frame. cells (K+1, 2) int (row, col); xy (K+1, 2) m; t (K+1,) s from now."""

    cells: np.ndarray
    xy: np.ndarray
    t: np.ndarray
    cost: float

    def velocity_at(self, lookahead: float) -> np.ndarray:
        """(2,) mean velocity from now to the path point at `lookahead` s (smooths the lattice's zig-zags)."""
        t = min(max(lookahead, self.t[1]), self.t[-1])
        p = np.array([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])])
        return (p - self.xy[0]) / t


def step_risk(risk: np.ndarray, cfg: PlannerConfig) -> np.ndarray:
    """(K, H, W) mean of the risk layers (T, H, W) in (k dt, (k+1) dt]; layers past the map's end repeat the last."""
    k, per_step = cfg.n_steps, int(round(cfg.dt / cfg.map_dt))
    idx = np.minimum(np.arange(1, k * per_step + 1), len(risk) - 1)
    return risk[idx].reshape(k, per_step, *risk.shape[1:]).mean(1)


def footprint_max(risk: np.ndarray, radius: float, dl: float) -> np.ndarray:
    """(K, H, W) max of risk over a disc of `radius` around every cell, per layer."""
    n = int(radius // dl)
    if n == 0:
        return risk
    ax = np.arange(-n, n + 1) * dl
    disc = np.hypot(ax[:, None], ax[None, :]) <= radius + 1e-9
    return maximum_filter(risk, footprint=disc[None], mode="constant", cval=0.0)


class SpatiotemporalPlanner:
    """Plans from the centre of a (T, H, W) risk map; reusable across replans with the same grid."""

    def __init__(self, config: PlannerConfig | None = None, dl: float = 0.12):
        self.cfg = config or PlannerConfig()
        self.dl = dl
        self.moves = move_set(self.cfg.v_max, self.cfg.dt, dl)

    def cell_costs(self, dynamic: np.ndarray, static: np.ndarray | None, blocked: np.ndarray | None,
                   terminal: np.ndarray | None = None):
        """Per-step arrival cost (K, H, W) and per-metre static cost (H, W) of the objective."""
        cfg = self.cfg
        cell = cfg.w_risk * cfg.dt * footprint_max(step_risk(dynamic, cfg), cfg.robot_radius, self.dl)
        if terminal is not None:
            cell = cell + cfg.w_time * cfg.dt * (np.asarray(terminal) > 0).astype(np.float32)[None]
        if blocked is not None:
            cell = cell + BLOCKED_COST * np.asarray(blocked, np.float32)[None]
        h, w = dynamic.shape[1:]
        per_m = np.full((h, w), cfg.w_motion, np.float32)
        if static is not None:
            per_m = per_m + cfg.w_static * np.asarray(static, np.float32) / cfg.v_max
        return cell.astype(np.float32), per_m

    def plan(self, dynamic: np.ndarray, terminal: np.ndarray, static: np.ndarray | None = None, start=None,
             blocked: np.ndarray | None = None, origin=(0.0, 0.0)) -> TimedPath:
        """dynamic (T, H, W) risk in [0, 1] (layer k at k * map_dt); terminal (H, W) remaining path cost (m, inf
        allowed); static (H, W) risk; start (row, col), the centre cell by default; blocked (H, W) bool;
        origin: (x, y) of cell (0, 0)'s centre in the output frame."""
        cfg = self.cfg
        dynamic = np.asarray(dynamic, dtype=np.float32)
        if dynamic.ndim != 3 or terminal.shape != dynamic.shape[1:]:
            raise SogmError(f"dynamic risk must be (T, H, W) and terminal (H, W), got {dynamic.shape} "
                            f"and {terminal.shape}")
        if static is not None and static.shape != terminal.shape:
            raise SogmError(f"static risk has shape {static.shape}, expected {terminal.shape}")
        _, h, w = dynamic.shape
        sr, sc = (h // 2, w // 2) if start is None else (int(start[0]), int(start[1]))
        cell_cost, per_m = self.cell_costs(dynamic, static, blocked, terminal)
        lengths = np.hypot(self.moves[:, 0], self.moves[:, 1]) * self.dl
        n = int(np.abs(self.moves).max())
        inf = np.float32(np.inf)
        padded = np.full((h + 2 * n, w + 2 * n), inf, np.float32)
        cost = np.full((h, w), inf, np.float32)
        cost[sr, sc] = 0.0
        choices = np.empty((cfg.n_steps, h, w), np.uint8)
        stacked = np.empty((len(self.moves), h, w), np.float32)
        for k in range(cfg.n_steps):
            padded[n:n + h, n:n + w] = cost
            for m, (dr, dc) in enumerate(self.moves):
                # arriving at (r, c) by move (dr, dc) means coming from (r - dr, c - dc)
                stacked[m] = padded[n - dr:n - dr + h, n - dc:n - dc + w] + lengths[m] * per_m
            choices[k] = stacked.argmin(0)
            cost = np.take_along_axis(stacked, choices[k][None].astype(np.intp), 0)[0] + cell_cost[k]
        total = cost + np.asarray(terminal, np.float32) / cfg.v_max
        end = np.unravel_index(int(np.argmin(total)), total.shape)
        best = float(total[end])
        if not np.isfinite(best):  # the terminal field is unreachable everywhere: stand still
            best = float("inf")
            cells = np.tile([sr, sc], (cfg.n_steps + 1, 1))
        else:
            cells = np.empty((cfg.n_steps + 1, 2), int)
            cells[-1] = end
            for k in range(cfg.n_steps - 1, -1, -1):
                cells[k] = cells[k + 1] - self.moves[choices[k][tuple(cells[k + 1])]]
        xy = np.stack([origin[0] + cells[:, 1] * self.dl, origin[1] + cells[:, 0] * self.dl], 1)
        return TimedPath(cells, xy, np.arange(cfg.n_steps + 1) * cfg.dt, best)


def heap_dijkstra(planner: SpatiotemporalPlanner, dynamic: np.ndarray, terminal: np.ndarray,
                  static: np.ndarray | None = None, start=None, blocked: np.ndarray | None = None) -> float:
    """The same optimum by a plain heap Dijkstra over the time-expanded graph (k, r, c), one node at a time.

    A reference for the vectorised sweep (tests) and its peer in benchmarks/planner.py; returns the optimal cost.
    """
    cfg = planner.cfg
    _, h, w = dynamic.shape
    cell_cost, per_m = planner.cell_costs(np.asarray(dynamic, np.float32), static, blocked, terminal)
    cell_cost, per_m = cell_cost.tolist(), per_m.tolist()
    terminal = (np.asarray(terminal, np.float64) / cfg.v_max).tolist()
    steps = [(int(dr), int(dc), float(np.hypot(dr, dc) * planner.dl)) for dr, dc in planner.moves]
    s = (0, h // 2, w // 2) if start is None else (0, int(start[0]), int(start[1]))
    best = {s: 0.0}
    heap = [(0.0, s)]
    done = float("inf")
    while heap:
        g, node = heapq.heappop(heap)
        if g > best[node] or g >= done:
            continue
        k, r, c = node
        if k == cfg.n_steps:
            done = min(done, g + terminal[r][c])
            continue
        layer = cell_cost[k]
        for dr, dc, length in steps:
            nr, nc = r + dr, c + dc
            if 0 <= nr < h and 0 <= nc < w:
                nxt = (k + 1, nr, nc)
                ng = g + length * per_m[nr][nc] + layer[nr][nc]
                if ng < best.get(nxt, float("inf")):
                    best[nxt] = ng
                    heapq.heappush(heap, (ng, nxt))
    return done
