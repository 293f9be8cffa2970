"""Session occupancy statistics: every voxel the session hit, observed by ray tracing in every frame.

Pass 1 places each frame in the world (deskewed), accumulates voxel centroids and hit counts, and
fits the ground. Pass 2 builds each frame's range image and counts, per query point (the session's
non-ground voxels; or other sessions' permanent candidates), the frames that saw it free or occupied.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from sogm.annotate.config import AnnotateConfig
from sogm.annotate.frames import Trajectory, rotate, to_sensor, world_points
from sogm.annotate.ground import GroundModel, fit_ground
from sogm.annotate.raytrace import SensorModel, estimate_sensor, range_image, trace
from sogm.annotate.voxels import VoxelAccumulator
from sogm.data.log import Session


def estimate_normals(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) -> (V, 3) unit normals from local neighbourhoods (Open3D), and (V,) their spread: the smallest
    eigenvalue of the neighbourhood's covariance over their sum, ~0 on a surface, up to 1/3 in a filled volume."""
    import open3d as o3d

    if len(points) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(points), 1)), np.zeros(len(points))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=20)
    pc.estimate_covariances(search)
    pc.estimate_normals(search)  # from the covariances just computed
    return np.asarray(pc.normals), smallest_eigenvalue_share(np.asarray(pc.covariances))


def smallest_eigenvalue_share(cov: np.ndarray) -> np.ndarray:
    """(V, 3, 3) symmetric -> (V,) smallest eigenvalue over the trace, in closed form (the trigonometric solution
    of the characteristic cubic; 3x faster than np.linalg.eigvalsh)."""
    a00, a11, a22, a01, a02, a12 = (cov[:, i, j] for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)))
    q = (a00 + a11 + a22) / 3
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2 * (a01 ** 2 + a02 ** 2 + a12 ** 2)) / 6)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22, b01, b02, b12 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps, a01 / ps, a02 / ps, a12 / ps
    det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    low = np.where(p > 0, q + 2 * p * np.cos(np.arccos(np.clip(det / 2, -1.0, 1.0)) / 3 + 2 * np.pi / 3), q)
    return np.maximum(low, 0.0) / np.maximum(3 * q, 1e-12)


def volume_voxels(spread: np.ndarray | None, cfg: AnnotateConfig) -> np.ndarray | None:
    """(V,) bool: voxels whose neighbourhood fills a volume (None for traces from before the spread was kept)."""
    return None if spread is None else spread > cfg.volume_spread


def tracing_normals(normals: np.ndarray, spread: np.ndarray, cfg: AnnotateConfig) -> np.ndarray:
    """The normals ray tracing judges incidence by: none (nan) where the voxels around fill a volume rather than
    lie on a surface. A person's path accumulated over a session is such a volume (a slab along the path), whose
    fitted normal is meaningless: for someone walking along the beams it lies across them, as if the slab were a
    wall seen edge-on, and the grazing rule would then never let the path be cleared."""
    return np.where(volume_voxels(spread, cfg)[:, None], np.nan, normals)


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
    spread: np.ndarray | None = None  # (V,) normals' spread (estimate_normals); None in traces from before it

    def to_arrays(self) -> dict:
        d = {k: getattr(self, k) for k in ("keys", "centroids", "normals", "hits", "ground", "free", "occ")}
        d["spread"] = np.zeros(len(self.keys)) if self.spread is None else self.spread
        d.update(self.ground_model.to_arrays())
        d["ring_edges"], d["ring_centres"] = self.sensor.ring_edges, self.sensor.ring_centres
        d["n_azimuth"] = np.array(self.sensor.n_azimuth)
        d["sensor_rows"] = np.array(self.sensor.rows)
        d["sensor_fit"] = np.array(json.dumps(self.sensor.fit))
        return d

    @classmethod
    def from_arrays(cls, d) -> "SessionTrace":
        files = getattr(d, "files", d)  # traces written before the sensor's rows and fit were kept: rings
        rows = str(d["sensor_rows"]) if "sensor_rows" in files else "rings"
        fit = json.loads(str(d["sensor_fit"])) if "sensor_fit" in files else {}
        return cls(*(np.asarray(d[k]) for k in ("keys", "centroids", "normals", "hits", "ground", "free", "occ")),
                   GroundModel.from_arrays(d),
                   SensorModel(np.asarray(d["ring_edges"]), np.asarray(d["ring_centres"]), int(d["n_azimuth"]),
                               rows, fit), spread=np.asarray(d["spread"]) if "spread" in files else None)


SHARED_BUDGET_MB = 400.0
_SHARED: dict[tuple, tuple] = {}  # (frame, world points, bytes), kept across the stages of a run in this process
_SHARED_LEFT = [SHARED_BUDGET_MB * 1e6]


def clear_frame_cache() -> None:
    """Forget the frames kept for the stages of a run (annotate_log calls it when it is done)."""
    _SHARED.clear()
    _SHARED_LEFT[0] = SHARED_BUDGET_MB * 1e6


class FrameSource:
    """Reads a session's frames placed in the world; keeps them in memory up to a budget.

    The frames kept are shared by every FrameSource of this process (keyed by the frame file, its size and
    modification time, and the session's poses), so that the later stages of a run (the map check, the labels) need
    not read and deskew them again. All together they hold at most SHARED_BUDGET_MB; a source that needs room
    takes it from other sessions' frames (oldest first), never from its own, and keeps at most `budget_mb`
    (0: it adds nothing)."""

    def __init__(self, session: Session, poses: np.ndarray, deskew: bool = True, budget_mb: float = 400):
        self.session, self.poses = session, poses
        self.traj = Trajectory(session.stamps, poses) if deskew else None
        self._left = min(budget_mb, SHARED_BUDGET_MB) * 1e6
        self._keys: dict[int, tuple] = {}  # frame index -> its key in the shared cache
        self._tag = hashlib.blake2b(np.ascontiguousarray(poses, np.float64).tobytes() + bytes([deskew]),
                                    digest_size=16).digest()

    def __len__(self) -> int:
        return len(self.session)

    def get(self, i: int):
        """-> (frame, world points (N, 3) float64)."""
        key = self._keys.get(i)
        if key is None:
            path = self.session.frame_path(i)
            st = path.stat()
            key = self._keys[i] = (str(path), st.st_size, st.st_mtime_ns, st.st_ino, self._tag)
        if key in _SHARED:
            return _SHARED[key][:2]
        f = self.session.read_frame(i)
        item = (f, world_points(f, self.poses[i], self.traj))
        size = item[1].nbytes + f.points.nbytes
        if size <= self._left:
            if _SHARED_LEFT[0] < size:
                for old in [k for k in _SHARED if k[-1] != self._tag]:  # oldest first
                    _SHARED_LEFT[0] += _SHARED.pop(old)[2]
                    if _SHARED_LEFT[0] >= size:
                        break
            if _SHARED_LEFT[0] >= size:
                _SHARED[key] = (*item, size)
                _SHARED_LEFT[0] -= size
                self._left -= size
        return item


def build_voxels(src: FrameSource, cfg: AnnotateConfig, progress: bool = True):
    """Pass 1: -> (keys, centroids, normals, spread, hits, ground mask, GroundModel, SensorModel)."""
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
    normals, spread = estimate_normals(cent, 3 * cfg.voxel)
    gm = fit_ground(cent, normals, cfg.ground_cell, cfg.ground_max_step, cfg.ground_normal_deg,
                    src.poses[:, 2, 3])
    # Voxels of the floor itself are not traced; a voxel at the foot of a wall mixes floor and wall
    # points (centroid a few cm up, normal not vertical) and is traced like the wall.
    ground = gm.is_ground(cent, cfg.ground_band, flat_normals(normals, cfg), 0.5 * cfg.ground_tight)
    return keys, cent, normals, spread, hits, ground, gm, sensor


def trace_stride(stamps: np.ndarray, cfg: AnnotateConfig) -> int:
    """Ray trace every k-th frame: cfg.trace_stride at 10 Hz, scaled with the lidar's rate (every 4th frame at
    20 Hz, every one at 5 Hz), so that as many frames a second are traced whatever the rate; every frame of a session
    shorter than 20 strides."""
    spacing = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.1
    k = max(1, int(round(cfg.trace_stride * 0.1 / max(spacing, 1e-3))))
    return k if len(stamps) >= 20 * k else 1


def observe(src: FrameSource, sensor: SensorModel, points: np.ndarray, normals: np.ndarray,
            cfg: AnnotateConfig, margin_abs: float, progress: bool = True, what: str = "ray tracing"
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pass 2: frames of the session that saw each query point (M, 3) free / occupied -> (M,), (M,) int32."""
    free = np.zeros(len(points), np.int32)
    occ = np.zeros(len(points), np.int32)
    if len(points) == 0:
        return free, occ
    gcos = np.cos(np.radians(cfg.grazing_deg))
    stride = trace_stride(src.session.stamps, cfg)
    pts32, nrm32 = points.astype(np.float32), normals.astype(np.float32)
    for i in tqdm(range(0, len(src), stride), desc=f"{what} {src.session.id}", disable=not progress, leave=False):
        f, pw = src.get(i)
        pose = src.poses[i]
        img = range_image(sensor, to_sensor(pw, pose), cfg.min_range)
        reach = float(np.max(img[0][np.isfinite(img[0])], initial=0.0))  # the least dilated level has the farthest
        rot, org = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        rel = pts32 - org
        sel = np.flatnonzero(np.einsum("ij,ij->i", rel, rel) < reach * reach)
        if len(sel) == 0:
            continue
        rs = rel[sel]
        fr, oc = trace(sensor, img, rotate(rs, rot), None, margin_abs, cfg.margin_bins, gcos, 0.5 * cfg.voxel,
                       normal_dot=np.einsum("ij,ij->i", nrm32[sel], rs))
        free[sel[fr]] += 1
        occ[sel[oc]] += 1
    return free, occ


def trace_session(src: FrameSource, cfg: AnnotateConfig, margin_abs: float | None = None,
                  progress: bool = True) -> SessionTrace:
    """Occupancy statistics of one session against its own frames."""
    t0 = time.perf_counter()
    keys, cent, normals, spread, hits, ground, gm, sensor = build_voxels(src, cfg, progress)
    t1 = time.perf_counter()
    q = np.flatnonzero(~ground)
    m_abs = cfg.margin_abs if margin_abs is None else margin_abs
    fq, oq = observe(src, sensor, cent[q], tracing_normals(normals[q], spread[q], cfg), cfg, m_abs, progress)
    free, occ = np.zeros(len(keys), np.int32), np.zeros(len(keys), np.int32)
    free[q], occ[q] = fq, oq
    return SessionTrace(keys, cent, normals, hits, ground, free, occ, gm, sensor,
                        {"voxels_s": t1 - t0, "ray_tracing_s": time.perf_counter() - t1}, spread)
