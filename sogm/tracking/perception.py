"""The robot's own perception for navigation: lidar points -> obstacle points -> points not in the static map
-> clusters -> tracks with velocities. No ground-truth labels are read here.

Frames: the world (z up), and the local grid (sogm.core.grid.GridConfig) centred on the robot and rotated with its
yaw: cell (r, c) has its centre at x = (c - H//2) dl, y = (r - H//2) dl in the robot frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from sogm.core.grid import GridConfig

SMOOTHING_DT = 0.1  # s: the sweep spacing PerceptionConfig.velocity_smoothing is given for
# slack of the tracker's time comparisons: stamps add up in floating point
_EPS = 1e-6


@dataclass(frozen=True)
class PerceptionConfig:
    z_min: float = 0.15  # m above ground: lower points are ground
    z_max: float = 1.9  # m: higher points are ceiling / overhangs that do not block
    map_margin: float = 0.25  # m: points this close to a static-map obstacle belong to the map
    cluster_gap: float = 0.36  # m: obstacle cells closer than this join one cluster
    gate: float = 0.9  # m: largest centroid jump matched to an existing track in one frame
    # weight of the newest velocity measurement when it comes 0.1 s after the last one; per second, not per
    # sweep, so that a 20 Hz lidar smooths over the same time as a 10 Hz one (per sweep, a standing person read
    # 0.25 m/s at 20 Hz)
    velocity_smoothing: float = 0.4
    # m/s: a centroid that moves faster is two clusters merging or one splitting, not someone walking (people
    # walk at up to ~2 m/s); the track takes the new position but keeps its velocity
    max_speed: float = 2.5
    moving_speed: float = 0.3  # m/s: tracks faster than this are extrapolated
    min_age: float = 0.1  # s a track must have been followed before its velocity counts
    max_unseen: float = 0.3  # s a track survives unseen
    # LinSOGM (and so DeepLinSOGM) draws the tracks the last sweep missed too (sogm.navigation.predictors.Perceiver)
    coast: bool = True
    # Splitting clusters that hold several people (people closer than cluster_gap merge into one cluster, whose
    # centroid then moves with none of them). A cluster is cut between the tracks predicted inside it: tracks
    # whose predicted position is within split_claim of one of its points, at least split_separation apart.
    split_claim: float = 0.3  # m; 0: never
    split_separation: float = 0.3  # m
    # A cluster reaching farther than this from its centroid is wider than anyone (a person's horizontal slice
    # is ~0.6 m across) and is cut into parts about split_piece across; inf: never
    max_person_reach: float = 0.6  # m
    split_piece: float = 0.7  # m

    def smoothing(self, dt: float) -> float:
        """Weight of a velocity measured over dt seconds: velocity_smoothing at 0.1 s, the same decay per second."""
        return 1.0 - (1.0 - self.velocity_smoothing) ** (dt / SMOOTHING_DT)


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def world_to_robot(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N, 2) world xy -> robot frame; pose (x, y, yaw)."""
    return (np.asarray(xy, float) - pose[:2]) @ yaw_rotation(pose[2])


def robot_to_world(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return np.asarray(xy, float) @ yaw_rotation(pose[2]).T + pose[:2]


def robot_xy_to_cells(xy: np.ndarray, grid: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) robot-frame xy -> (rows, cols) int and an inside-the-grid mask."""
    h = grid.size
    cols = np.rint(xy[:, 0] / grid.dl).astype(int) + h // 2
    rows = np.rint(xy[:, 1] / grid.dl).astype(int) + h // 2
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < h)
    return rows, cols, inside


def cell_centres_world(pose: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(H, W, 2) world xy of every local-grid cell centre."""
    h = grid.size
    ax = (np.arange(h) - h // 2) * grid.dl
    local = np.stack(np.meshgrid(ax, ax, indexing="xy"), -1).reshape(-1, 2)  # [r, c] -> (x = ax[c], y = ax[r])
    return robot_to_world(local, pose).reshape(h, h, 2)


@dataclass
class StaticMap:
    """A world raster of static obstacles (row = y), e.g. the robot's map of the session.

    origin: world xy of cell (0, 0)'s centre; resolution: m per cell."""

    occupied: np.ndarray
    origin: np.ndarray
    resolution: float
    _dist: np.ndarray | None = field(default=None, repr=False)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) approximate distance (m) from world points to the nearest occupied cell (0 outside the raster)."""
        if self._dist is None:
            self._dist = ndimage.distance_transform_edt(~self.occupied) * self.resolution
        ij = np.rint((np.asarray(xy) - self.origin) / self.resolution).astype(int)
        h, w = self.occupied.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        d = np.zeros(len(ij))
        d[ok] = self._dist[ij[ok, 1], ij[ok, 0]]
        return d

    def sample(self, xy: np.ndarray) -> np.ndarray:
        """(...,) bool occupancy at world points (...,2) by nearest cell; outside the raster counts as occupied."""
        ij = np.rint((np.asarray(xy) - self.origin) / self.resolution).astype(int)
        h, w = self.occupied.shape
        ok = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
        out = np.ones(ij.shape[:-1], bool)
        out[ok] = self.occupied[ij[ok][:, 1], ij[ok][:, 0]]
        return out

    def local(self, pose: np.ndarray, grid: GridConfig) -> np.ndarray:
        """(H, W) float32 occupancy of the local grid around pose."""
        return self.sample(cell_centres_world(pose, grid)).astype(np.float32)


def obstacle_points(points_sensor: np.ndarray, T_world_sensor: np.ndarray, cfg: PerceptionConfig) -> np.ndarray:
    """(N, 3) sensor-frame points -> (M, 2) world xy of points in the blocking height band."""
    p = points_sensor @ T_world_sensor[:3, :3].T + T_world_sensor[:3, 3]
    keep = (p[:, 2] > cfg.z_min) & (p[:, 2] < cfg.z_max)
    return p[keep, :2]


def new_points(xy_world: np.ndarray, static_map: StaticMap, cfg: PerceptionConfig) -> np.ndarray:
    """The obstacle points not explained by the static map."""
    return xy_world[static_map.distance(xy_world) > cfg.map_margin]


def cluster(xy_world: np.ndarray, cfg: PerceptionConfig, cell: float = 0.12) -> tuple[np.ndarray, np.ndarray]:
    """Connected components of the points on a `cell` raster, cells joined within cluster_gap.

    Returns labels (N,) int in 0..K-1 and centroids (K, 2)."""
    if len(xy_world) == 0:
        return np.zeros(0, int), np.zeros((0, 2))
    ij = np.floor(xy_world / cell).astype(np.int64)
    ij -= ij.min(0)
    shape = tuple(ij.max(0) + 1)
    occ = np.zeros(shape, bool)
    occ[ij[:, 0], ij[:, 1]] = True
    n = max(1, int(round(cfg.cluster_gap / cell / 2)))
    grown = ndimage.binary_dilation(occ, iterations=n)
    lab, _ = ndimage.label(grown, structure=np.ones((3, 3)))
    return _relabel(xy_world, lab[ij[:, 0], ij[:, 1]])  # components holding no point drop out


def _relabel(xy: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels made dense (0..K-1, in their order) and the centroid of each."""
    _, labels = np.unique(labels, return_inverse=True)
    counts = np.bincount(labels)
    cent = np.stack([np.bincount(labels, xy[:, d]) for d in range(2)], 1) / counts[:, None]
    return labels, cent


def _kmeans(pts: np.ndarray, starts: np.ndarray, iterations: int = 4) -> np.ndarray:
    """(N,) index of the nearest centre after a few Lloyd iterations from `starts` (K, 2)."""
    centres = starts.astype(float, copy=True)
    for _ in range(iterations + 1):
        nearest = np.argmin(((pts[:, None] - centres[None]) ** 2).sum(-1), 1)
        for q in range(len(centres)):
            if (nearest == q).any():
                centres[q] = pts[nearest == q].mean(0)
    return nearest


def _spread_starts(pts: np.ndarray, k: int) -> np.ndarray:
    """k points of pts, each the farthest from those chosen before (the first: pts[0])."""
    chosen = [0]
    d = ((pts - pts[0]) ** 2).sum(1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, ((pts - pts[chosen[-1]]) ** 2).sum(1))
    return pts[chosen]


def split_merged(xy_world: np.ndarray, labels: np.ndarray, predicted: np.ndarray,
                 cfg: PerceptionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cut the clusters of `cluster` that hold several people; returns new (labels, centroids).

    predicted (T, 2): where the live tracks should be now. A cluster that two or more of them fall in (see
    PerceptionConfig.split_claim) is cut between them, so that people who walk into each other's cluster_gap
    keep their own tracks. A cluster wider than max_person_reach is then cut into split_piece parts (a group
    that arrived together). Both cuts are k-means on the cluster's points."""
    if len(xy_world) == 0:
        return labels, np.zeros((0, 2))
    labels = labels.copy()
    fresh = int(labels.max()) + 1
    if len(predicted) >= 2 and cfg.split_claim > 0:
        d, j = cKDTree(xy_world).query(predicted, distance_upper_bound=cfg.split_claim)
        inside = np.isfinite(d)
        owner, seeds = labels[j[inside]], predicted[inside]
        for k in np.unique(owner):
            starts = []
            for s in seeds[owner == k]:
                if all(np.hypot(*(s - o)) >= cfg.split_separation for o in starts):
                    starts.append(s)
            if len(starts) < 2:
                continue
            idx = np.flatnonzero(labels == k)
            part = _kmeans(xy_world[idx], np.array(starts))
            labels[idx[part > 0]] = fresh + part[part > 0]
            fresh += len(starts)
    labels, cent = _relabel(xy_world, labels)
    if np.isfinite(cfg.max_person_reach):
        reach = np.zeros(len(cent))
        np.maximum.at(reach, labels, np.hypot(*(xy_world - cent[labels]).T))
        for k in np.flatnonzero(reach > cfg.max_person_reach):
            idx = np.flatnonzero(labels == k)
            pts = xy_world[idx]
            n_parts = int(np.ceil(np.hypot(*np.ptp(pts, 0)) / cfg.split_piece))
            if n_parts < 2:
                continue
            part = _kmeans(pts, _spread_starts(pts, n_parts))
            labels[idx[part > 0]] = fresh + part[part > 0]
            fresh += n_parts
        labels, cent = _relabel(xy_world, labels)
    return labels, cent


@dataclass
class Track:
    """A followed cluster; times in s on the tracker's clock (the sum of the dt it was fed)."""

    id: int
    position: np.ndarray
    velocity: np.ndarray
    first_seen: float
    last_seen: float
    matched: bool = False  # whether it was ever matched again after it began (velocity 0 until then)


class Tracker:
    """Nearest-centroid tracks of the clusters of new points, with smoothed constant-velocity estimates."""

    def __init__(self, cfg: PerceptionConfig | None = None):
        self.cfg = cfg or PerceptionConfig()
        self.tracks: list[Track] = []
        self._next = 0
        self.time = 0.0

    def update(self, centroids: np.ndarray, dt: float) -> np.ndarray:
        """Match this frame's cluster centroids (K, 2), dt s after the last frame; returns (K,) index into
        self.tracks for each cluster."""
        cfg = self.cfg
        self.time += dt
        k = len(centroids)
        assign = np.full(k, -1)
        if self.tracks and k:
            gap = np.array([max(self.time - t.last_seen, _EPS) for t in self.tracks])
            pred = np.array([t.position + t.velocity * g for t, g in zip(self.tracks, gap)])
            d = np.hypot(*(pred[:, None] - centroids[None]).transpose(2, 0, 1))
            rows, cols = linear_sum_assignment(np.where(d < cfg.gate, d, 1e6))
            ok = d[rows, cols] < cfg.gate
            for ti, ci in zip(rows[ok], cols[ok]):
                t = self.tracks[ti]
                measured = (centroids[ci] - t.position) / gap[ti]
                if np.hypot(*measured) <= cfg.max_speed:
                    a = cfg.smoothing(gap[ti]) if t.matched else 1.0
                    t.velocity = a * measured + (1 - a) * t.velocity
                t.matched = True
                t.position = centroids[ci].copy()
                t.last_seen = self.time
                assign[ci] = ti
        for ci in np.flatnonzero(assign < 0):
            self.tracks.append(Track(self._next, centroids[ci].copy(), np.zeros(2), self.time, self.time))
            self._next += 1
            assign[ci] = len(self.tracks) - 1
        keep = [self.time - t.last_seen <= cfg.max_unseen + _EPS for t in self.tracks]
        new_index = np.cumsum(keep) - 1
        self.tracks = [t for t, kp in zip(self.tracks, keep) if kp]
        return new_index[assign]

    def predicted_positions(self, dt: float) -> np.ndarray:
        """(T, 2) where each live track should be dt s from now, at its velocity."""
        now = self.time + dt
        return np.array([t.position + t.velocity * (now - t.last_seen) for t in self.tracks]).reshape(-1, 2)

    def velocities(self, index: np.ndarray) -> np.ndarray:
        """(K, 2) velocity of the tracks at `index`, zero for young or slow tracks."""
        cfg = self.cfg
        old = [t.matched and self.time - t.first_seen >= cfg.min_age - _EPS for t in self.tracks]
        v = np.array([t.velocity if o else np.zeros(2) for t, o in zip(self.tracks, old)]).reshape(-1, 2)
        v = v[index] if len(index) else np.zeros((0, 2))
        slow = np.hypot(v[:, 0], v[:, 1]) < cfg.moving_speed
        v[slow] = 0.0
        return v


def track_clusters(xy_world: np.ndarray, tracker: Tracker, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sweep's points (N, 2) -> clusters split by the tracks (split_merged) -> tracks. Returns the points'
    cluster labels (N,), the centroids (K, 2) and each cluster's index into tracker.tracks (K,)."""
    labels, centroids = cluster(xy_world, tracker.cfg)
    labels, centroids = split_merged(xy_world, labels, tracker.predicted_positions(dt), tracker.cfg)
    return labels, centroids, tracker.update(centroids, dt)
