"""Grid navigation shared by the crowd and the robot: 8-connected graphs, distance fields, paths."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

_STEPS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


class NavGrid:
    """Free cells of a world for a body of radius `inflate`, with a clearance-aware step cost.

    Cells are (row = y, col = x) at `resolution` m; `origin` is the world xy of cell (0, 0)'s centre.
    """

    def __init__(self, world, inflate: float, resolution: float = 0.2, wall_penalty: float = 0.0):
        occ, origin = world.occupancy(0.1)
        if resolution != 0.1:  # coarsen: a coarse cell is blocked if any fine cell under it is
            k = int(round(resolution / 0.1))
            h, w = occ.shape[0] // k * k, occ.shape[1] // k * k
            occ = occ[:h, :w].reshape(h // k, k, w // k, k).any((1, 3))
            origin = origin + 0.1 * (k - 1) / 2
        self.resolution, self.origin = resolution, origin
        self.clear = ndimage.distance_transform_edt(~occ) * resolution - resolution / 2  # m to nearest obstacle cell
        free = self.clear >= inflate
        lab, n = ndimage.label(free)
        sizes = np.bincount(lab.ravel())[1:]
        self.free = lab == 1 + int(np.argmax(sizes)) if n else free
        self.shape = self.free.shape
        idx = np.flatnonzero(self.free.ravel())
        self.node_of = np.full(self.free.size, -1, np.int64)
        self.node_of[idx] = np.arange(len(idx))
        self.cell_of = idx
        rows, cols, wts = [], [], []
        r, c = np.divmod(idx, self.shape[1])
        penalty = 1.0 + wall_penalty * np.exp(-(self.clear.ravel()[idx] - inflate) / 0.4)
        for dr, dc in _STEPS:
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < self.shape[0]) & (cc >= 0) & (cc < self.shape[1])
            nb = np.full(len(idx), -1)
            nb[ok] = self.node_of[rr[ok] * self.shape[1] + cc[ok]]
            ok = nb >= 0
            if dr and dc:  # no diagonal corner cutting
                ok &= (self.node_of[np.clip(r + dr, 0, self.shape[0] - 1) * self.shape[1] + c] >= 0)
                ok &= (self.node_of[r * self.shape[1] + np.clip(c + dc, 0, self.shape[1] - 1)] >= 0)
            rows.append(np.flatnonzero(ok))
            cols.append(nb[ok])
            wts.append(np.hypot(dr, dc) * resolution * 0.5 * (penalty[ok] + penalty[nb[ok]]))
        n = len(idx)
        self.graph = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))

    def cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cell holding each point (N, 2), clamped to the grid."""
        ij = np.rint((np.atleast_2d(xy) - self.origin) / self.resolution).astype(np.int64)
        r, c = ij[:, 1], ij[:, 0]
        np.clip(r, 0, self.shape[0] - 1, out=r)
        np.clip(c, 0, self.shape[1] - 1, out=c)
        return r, c

    def xy(self, node: np.ndarray) -> np.ndarray:
        r, c = np.divmod(self.cell_of[node], self.shape[1])
        return self.origin + self.resolution * np.stack([c, r], -1)

    def nearest_node(self, xy: np.ndarray) -> np.ndarray:
        """Nearest free node to each point (N, 2) (searches outward when the point's cell is blocked)."""
        r, c = self.cell(xy)
        node = self.node_of[r * self.shape[1] + c]
        if np.any(node < 0):
            _, (ir, ic) = ndimage.distance_transform_edt(~self.free, return_indices=True)
            bad = node < 0
            node[bad] = self.node_of[ir[r[bad], c[bad]] * self.shape[1] + ic[r[bad], c[bad]]]
        return node

    def distance_fields(self, sources_xy: np.ndarray) -> np.ndarray:
        """Geodesic distance (m) from each source to every cell: (K, H, W), inf where unreachable."""
        d = dijkstra(self.graph, indices=self.nearest_node(sources_xy))
        out = np.full((len(sources_xy), self.free.size), np.inf)
        out[:, self.cell_of] = d
        return out.reshape(len(sources_xy), *self.shape)

    def path(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray | None:
        """Shortest path (M, 2) from start to goal over free cells, or None if unreachable."""
        s, g = self.nearest_node(np.array([start_xy, goal_xy]))
        dist, pred = dijkstra(self.graph, indices=int(s), return_predecessors=True)
        if not np.isfinite(dist[g]):
            return None
        nodes = [int(g)]
        while nodes[-1] != s:
            nodes.append(int(pred[nodes[-1]]))
        return self.xy(np.array(nodes[::-1]))

    def reachable_from(self, start_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geodesic distance to every node from start, and the predecessor tree."""
        s = self.nearest_node(np.atleast_2d(start_xy))[0]
        return dijkstra(self.graph, indices=int(s), return_predecessors=True)

    def trace(self, pred: np.ndarray, start_node: int, goal_node: int) -> np.ndarray:
        nodes = [int(goal_node)]
        while nodes[-1] != start_node and nodes[-1] >= 0:
            nodes.append(int(pred[nodes[-1]]))
        return self.xy(np.array(nodes[::-1]))
