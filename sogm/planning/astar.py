"""Static 2D planning on a cost grid: A* (a baseline that ignores time) and a cost-to-go field.

Grids are (H, W) with row = y index and column = x index (the SOGM / costmap convention). A move between
8-connected cells a -> b costs its length (m) times 1 + weight * (risk[a] + risk[b]) / 2; blocked cells are
impassable. Both functions use that same edge cost, so the A* path cost equals the cost-to-go at the start.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from sogm.core.errors import SogmError

_MOVES = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_LENGTHS = np.hypot(_MOVES[:, 0], _MOVES[:, 1])


@dataclass
class GridPath:
    cells: np.ndarray  # (N, 2) int (row, col), start first
    cost: float  # sum of edge costs (m, risk-weighted); inf when no path exists
    expanded: int = 0  # nodes popped by the search

    @property
    def found(self) -> bool:
        return np.isfinite(self.cost)


def _check(risk: np.ndarray, cell, name: str) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < risk.shape[0] and 0 <= c < risk.shape[1]):
        raise SogmError(f"{name} cell {(r, c)} is outside the {risk.shape} grid")
    return r, c


def astar_2d(risk: np.ndarray, start, goal, blocked: np.ndarray | None = None, dl: float = 0.12,
             weight: float = 10.0) -> GridPath:
    """Shortest 8-connected path from start to goal (row, col) on risk (H, W) in [0, 1].

    Heap A* with the octile distance as its (admissible) heuristic."""
    risk = np.asarray(risk, dtype=np.float64)
    h, w = risk.shape
    (sr, sc), (gr, gc) = _check(risk, start, "start"), _check(risk, goal, "goal")
    blocked = np.zeros((h, w), bool) if blocked is None else np.asarray(blocked, bool)
    flat_risk, flat_blocked = risk.ravel().tolist(), blocked.ravel().tolist()
    flat_blocked[sr * w + sc] = False  # the robot may stand where it is
    steps = [(int(dr), int(dc), float(n) * dl) for (dr, dc), n in zip(_MOVES, _LENGTHS)]
    diag = (2**0.5 - 2) * dl

    def heuristic(r: int, c: int) -> float:
        a, b = abs(r - gr), abs(c - gc)
        return dl * (a + b) + diag * min(a, b)

    start_i, goal_i = sr * w + sc, gr * w + gc
    g = {start_i: 0.0}
    parent = {start_i: -1}
    heap = [(heuristic(sr, sc), 0.0, start_i)]
    closed = set()
    while heap:
        _, gi, i = heapq.heappop(heap)
        if i in closed:
            continue
        closed.add(i)
        if i == goal_i:
            break
        r, c = divmod(i, w)
        ri = flat_risk[i]
        for dr, dc, length in steps:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w):
                continue
            j = nr * w + nc
            if flat_blocked[j] or j in closed:
                continue
            ng = gi + length * (1.0 + weight * 0.5 * (ri + flat_risk[j]))
            if ng < g.get(j, np.inf):
                g[j] = ng
                parent[j] = i
                heapq.heappush(heap, (ng + heuristic(nr, nc), ng, j))
    if goal_i not in closed:
        return GridPath(np.array([[sr, sc]]), float("inf"), len(closed))
    path = [goal_i]
    while parent[path[-1]] >= 0:
        path.append(parent[path[-1]])
    cells = np.array([divmod(i, w) for i in reversed(path)], dtype=int)
    return GridPath(cells, g[goal_i], len(closed))


def grid_edges(risk: np.ndarray, blocked: np.ndarray, dl: float, weight: float) -> tuple[list, list, list]:
    """The 8-connected moves between free cells of a grid, as lists (one array per move direction) of source cell,
    destination cell (flat indices) and cost: the move's length (m) times 1 + weight * the mean risk of its ends."""
    h, w = risk.shape
    rows, cols = np.mgrid[0:h, 0:w]
    src, dst, wts = [], [], []
    for (dr, dc), length in zip(_MOVES, _LENGTHS):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        a_r, a_c, b_r, b_c = rows[ok], cols[ok], r2[ok], c2[ok]
        free = ~blocked[a_r, a_c] & ~blocked[b_r, b_c]
        a_r, a_c, b_r, b_c = a_r[free], a_c[free], b_r[free], b_c[free]
        src.append(a_r * w + a_c)
        dst.append(b_r * w + b_c)
        wts.append(length * dl * (1.0 + weight * 0.5 * (risk[a_r, a_c] + risk[b_r, b_c])))
    return src, dst, wts


def cost_to_go(risk: np.ndarray, goal, blocked: np.ndarray | None = None, dl: float = 0.12,
               weight: float = 10.0) -> np.ndarray:
    """(H, W) cost (m, risk-weighted, as astar_2d) from every cell to goal; inf where unreachable.

    Vectorised: builds the 8-connected grid graph as a sparse matrix and runs scipy's Dijkstra once from the goal.
    """
    risk = np.asarray(risk, dtype=np.float64)
    h, w = risk.shape
    gr, gc = _check(risk, goal, "goal")
    blocked = np.zeros((h, w), bool) if blocked is None else np.asarray(blocked, bool).copy()
    blocked[gr, gc] = False
    src, dst, wts = grid_edges(risk, blocked, dl, weight)
    graph = coo_matrix((np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))), shape=(h * w, h * w))
    # The edge set is symmetric, so distances from the goal equal distances to it.
    dist = dijkstra(graph.tocsr(), directed=True, indices=gr * w + gc)
    return dist.reshape(h, w)
