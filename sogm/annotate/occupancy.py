"""Session occupancy statistics: every voxel the session hit, observed by ray tracing in every frame.

Pass 1 places each frame in the world (deskewed), accumulates voxel centroids and hit counts, and
fits the ground. Pass 2 builds each frame's range image and counts, per query point (the session's
non-ground voxels; or other sessions' permanent candidates), the frames that saw it free or occupied.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from sogm.annotate.config import AnnotateConfig
from sogm.annotate.frames import Trajectory, to_sensor, world_points
from sogm.annotate.ground import GroundModel, fit_ground
from sogm.annotate.raytrace import SensorModel, estimate_sensor, range_image, trace
from sogm.annotate.voxels import VoxelAccumulator
from sogm.data.log import Session


def estimate_normals(points: np.ndarray, radius: float) -> np.ndarray:
    """(V, 3) -> (V, 3) unit normals from local neighbourhoods (Open3D)."""
    import open3d as o3d

    if len(points) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(points), 1))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=20))
    return np.asarray(pc.normals)


def flat_normals(normals: np.ndarray, cfg: AnnotateConfig) -> np.ndarray:
    return np.abs(normals[:, 2]) >= np.cos(np.radians(cfg.ground_normal_deg))


@dataclass
class SessionTrace:
    keys: np.ndarray  # (V,) int64 sorted voxel keys of everything the session hit
    centroids: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    hits: np.ndarray  # (V,) frames with a return in the voxel
    ground: np.ndarray  # (V,) bool, centroid within the ground band
    free: np.ndarray  # (V,) frames that saw the voxel free (0 for ground voxels: not traced)
    occ: np.ndarray  # (V,) frames that saw it occupied
    ground_model: GroundModel
    sensor: SensorModel
    timings: dict = field(default_factory=dict)

    def to_arrays(self) -> dict:
        d = {k: getattr(self, k) for k in ("keys", "centroids", "normals", "hits", "ground", "free", "occ")}
        d.update(self.ground_model.to_arrays())
        d["ring_edges"], d["ring_centres"] = self.sensor.ring_edges, self.sensor.ring_centres
        d["n_azimuth"] = np.array(self.sensor.n_azimuth)
        return d

    @classmethod
    def from_arrays(cls, d) -> "SessionTrace":
        return cls(*(np.asarray(d[k]) for k in ("keys", "centroids", "normals", "hits", "ground", "free", "occ")),
                   GroundModel.from_arrays(d),
                   SensorModel(np.asarray(d["ring_edges"]), np.asarray(d["ring_centres"]), int(d["n_azimuth"])))


class FrameSource:
    """Reads a session's frames placed in the world; keeps them in memory up to a budget."""

    def __init__(self, session: Session, poses: np.ndarray, deskew: bool = True, budget_mb: float = 400):
        self.session, self.poses = session, poses
        self.traj = Trajectory(session.stamps, poses) if deskew else None
        self._cache: dict[int, tuple] = {}
        self._left = budget_mb * 1e6

    def __len__(self) -> int:
        return len(self.session)

    def get(self, i: int):
        """-> (frame, world points (N, 3) float64)."""
        if i in self._cache:
            return self._cache[i]
        f = self.session.read_frame(i)
        item = (f, world_points(f, self.poses[i], self.traj))
        size = item[1].nbytes + f.points.nbytes
        if size <= self._left:
            self._cache[i] = item
            self._left -= size
        return item


def build_voxels(src: FrameSource, cfg: AnnotateConfig, progress: bool = True):
    """Pass 1: -> (keys, centroids, normals, hits, ground mask, GroundModel, SensorModel)."""
    n = len(src)
    acc = VoxelAccumulator(cfg.voxel)
    sample = set(np.linspace(0, n - 1, min(n, 5)).round().astype(int).tolist())
    sens_pts, sens_rings = [], []
    for i in tqdm(range(n), desc=f"voxels {src.session.id}", disable=not progress, leave=False):
        f, pw = src.get(i)
        acc.add(pw)
        if i in sample:
            sens_pts.append(f.points)
            sens_rings.append(f.ring)
    keys, cent, hits = acc.result()
    sensor = estimate_sensor(sens_pts, sens_rings, min_range=cfg.min_range)
    normals = estimate_normals(cent, 3 * cfg.voxel)
    gm = fit_ground(cent, normals, cfg.ground_cell, cfg.ground_max_step, cfg.ground_normal_deg,
                    src.poses[:, 2, 3])
    # Voxels of the floor itself are not traced; a voxel at the foot of a wall mixes floor and wall
    # points (centroid a few cm up, normal not vertical) and is traced like the wall.
    ground = gm.is_ground(cent, cfg.ground_band, flat_normals(normals, cfg), 0.5 * cfg.ground_tight)
    return keys, cent, normals, hits, ground, gm, sensor


def observe(src: FrameSource, sensor: SensorModel, points: np.ndarray, normals: np.ndarray,
            cfg: AnnotateConfig, margin_abs: float, progress: bool = True, what: str = "ray tracing"
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pass 2: frames of the session that saw each query point (M, 3) free / occupied -> (M,), (M,) int32."""
    free = np.zeros(len(points), np.int32)
    occ = np.zeros(len(points), np.int32)
    if len(points) == 0:
        return free, occ
    gcos = np.cos(np.radians(cfg.grazing_deg))
    stride = cfg.trace_stride if len(src) >= 20 * cfg.trace_stride else 1
    pts32, nrm32 = points.astype(np.float32), normals.astype(np.float32)
    for i in tqdm(range(0, len(src), stride), desc=f"{what} {src.session.id}", disable=not progress, leave=False):
        f, pw = src.get(i)
        pose = src.poses[i]
        img = range_image(sensor, to_sensor(pw, pose), cfg.min_range)
        reach = float(np.max(img[np.isfinite(img)], initial=0.0))
        rot, org = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        rel = pts32 - org
        sel = np.flatnonzero(np.einsum("ij,ij->i", rel, rel) < reach * reach)
        if len(sel) == 0:
            continue
        fr, oc = trace(sensor, img, rel[sel] @ rot, nrm32[sel] @ rot,
                       margin_abs, cfg.margin_bins, gcos, 0.5 * cfg.voxel)
        free[sel[fr]] += 1
        occ[sel[oc]] += 1
    return free, occ


def trace_session(src: FrameSource, cfg: AnnotateConfig, margin_abs: float | None = None,
                  progress: bool = True) -> SessionTrace:
    """Occupancy statistics of one session against its own frames."""
    t0 = time.perf_counter()
    keys, cent, normals, hits, ground, gm, sensor = build_voxels(src, cfg, progress)
    t1 = time.perf_counter()
    q = np.flatnonzero(~ground)
    m_abs = cfg.margin_abs if margin_abs is None else margin_abs
    fq, oq = observe(src, sensor, cent[q], normals[q], cfg, m_abs, progress)
    free, occ = np.zeros(len(keys), np.int32), np.zeros(len(keys), np.int32)
    free[q], occ[q] = fq, oq
    return SessionTrace(keys, cent, normals, hits, ground, free, occ, gm, sensor,
                        {"voxels_s": t1 - t0, "ray_tracing_s": time.perf_counter() - t1})
