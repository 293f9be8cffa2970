"""The robot's prior map: a mapping session of the episode's building, annotated, projected to 2D.

A user's robot does not have the simulator's static map. It has what `sogm annotate` made of a mapping session:
the permanent map (LOG/annotation/map/map.npz). For an episode's world (its seed), `prior_map` simulates the
building's mapping session (sogm.simulator.simulate, session 0: the furniture where it stood that day, none of
the episode's session moved yet, 0-2 people), annotates it (kiss-icp poses, ray-traced free space), and keeps the
permanent voxels that at least MIN_SWEEPS sweeps returned from (people the annotation missed were returned from
for a moment). The robot's 2D map (`PriorMap.static_map`) is every such voxel in the height band the tracker
reads as obstacles (PerceptionConfig.z_min to z_max above the annotation's ground model), on the map grid:
walls, pillars, shelves, and the furniture the mapping session saw standing still (with one session the
annotation cannot tell furniture from structure). People walked through it and are not in it. What was added
since, the lidar sees as points off the map (the navigator's tracker); what has gone, the navigator clears as its
lidar sees through it (sogm.navigation.map_update).

The map frame: the annotation's world is the mapping session's first sensor frame. It is placed in the
simulator's world by the one rigid transform (x, y, yaw, height) that best fits the annotation's trajectory onto
the session's true one, as a trajectory benchmark aligns an estimate: it stands for a user placing their map,
and leaves whatever the odometry distorted within the map in it.

Cache: one file per (world seed, preset, mapping sweeps) under a folder, `<preset>_<seed>_<frames>.npz`, so that
every episode of a world (every predictor, both pose sources) shares one annotation. A lock file makes a second
process wait for the first one's map instead of building it again, and the map is written atomically; the
mapping log is built in a private temporary folder and deleted.
"""

from __future__ import annotations

import fcntl
import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from sogm.annotate.ground import GroundModel
from sogm.annotate.occupancy import SessionTrace
from sogm.annotate.pipeline import annotate_log, load_map
from sogm.annotate.voxels import lookup
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import save_npz
from sogm.data.annotation import annotation_poses, session_dir
from sogm.simulator import simulate
from sogm.simulator.world import World
from sogm.tracking.perception import StaticMap

# Bumped whenever the same (seed, preset, frames) would give another map, so that old cache files are rebuilt
PRIOR_MAP_VERSION = 1
# the mapping session's crowd level: session 0 holds 0-2 people at any level but NONE (sogm.simulator.simulation)
MAPPING_CROWD = "LOW"
# A map voxel that fewer sweeps than this returned from is left out. The permanent map keeps a few voxels of people
# walking in the mapping session that no ray saw free after they left (one session: no other to see them gone);
# their voxels are returned from for a moment (2-3 sweeps), structure for many. Measured on seed 0, 400 sweeps: the
# cells on a person's path fell from 164 to 5, the walls seen within one cell from 79.1 to 78.2 %.
MIN_SWEEPS = 5
# The map's objects that may have moved since the mapping session (PriorMap.movable_voxels): at most this across (m)
# and with no point between FURNITURE_HEIGHT (door height) and TALL_CHECK m above the floor (the simulated ceilings
# are 2.5 m or higher, so a point there is of something that reaches up to the ceiling, not of the ceiling)
FURNITURE_EXTENT, FURNITURE_HEIGHT, TALL_CHECK = 3.0, 2.0, 2.4


@dataclass
class PriorMap:
    """The robot's 3D map in the simulator's world frame: points (M, 3) float32 and their height above the
    floor (M,), with what built it (meta: timings, people in the mapping session, the map-to-world fit).

    truth: what the mapping session truly was, to check the map against (the robot reads only points and height):
    robot_xy (T, 2) its path, people_xy (T, A, 2) and people_radius (A,)."""

    points: np.ndarray
    height: np.ndarray
    meta: dict = field(default_factory=dict)
    truth: dict = field(default_factory=dict)

    def static_map(self, origin: np.ndarray, shape: tuple[int, int], resolution: float, z_min: float,
                   z_max: float) -> StaticMap:
        """The 2D map (row = y) on the grid of cell (0, 0)'s centre `origin`: a cell is occupied where a map point
        between z_min and z_max above the floor falls in it (the band the tracker reads as obstacles)."""
        band = (self.height > z_min) & (self.height < z_max)
        return StaticMap(rasterise(self.points[band, :2], origin, shape, resolution), np.asarray(origin, float),
                         resolution)

    def movable_voxels(self, static_map: StaticMap, z_min: float, z_max: float, dz: float = 0.05) -> np.ndarray:
        """(H, W, K) bool, on the grid of `static_map` (this map's, from static_map()): the heights of the points of
        every object of the map that may have moved since, in K bins of dz m from z_min above the floor; what
        sogm.navigation.map_update reads a ray as seeing through.

        An object is a connected group of occupied cells. It may have moved when it is at most FURNITURE_EXTENT m
        across and has no point between FURNITURE_HEIGHT and TALL_CHECK m above the floor, as the annotation's
        furniture prior has it: walls, pillars and shelving are long or reach the ceiling, and never leave the map
        (a ray through a window, or through a wall the map placed a little off, is no sign that it has gone)."""
        occ, origin, res = static_map.occupied, static_map.origin, static_map.resolution
        labels, n = ndimage.label(occ, structure=np.ones((3, 3)))
        boxes = ndimage.find_objects(labels)
        across = np.array([np.hypot(b[0].stop - b[0].start, b[1].stop - b[1].start) * res for b in boxes])
        i, j, ok = _cells(self.points[:, :2], origin, occ.shape, res)
        tall = ok & (self.height > FURNITURE_HEIGHT) & (self.height < TALL_CHECK)
        reaches_up = np.zeros(n + 1, bool)
        reaches_up[labels[j[tall], i[tall]]] = True
        movable = np.concatenate([[False], across <= FURNITURE_EXTENT]) & ~reaches_up
        band = ok & (self.height > z_min) & (self.height < z_max)
        out = np.zeros((*occ.shape, int(np.ceil((z_max - z_min) / dz))), bool)
        k = ((self.height - z_min) / dz).astype(int)
        keep = band & (k < out.shape[2]) & movable[labels[np.where(ok, j, 0), np.where(ok, i, 0)]]
        out[j[keep], i[keep], k[keep]] = True
        return out


def _cells(xy: np.ndarray, origin: np.ndarray, shape: tuple[int, int], resolution: float):
    """Columns, rows and an on-the-grid mask of world points (N, 2)."""
    ij = np.rint((np.asarray(xy, float) - origin) / resolution).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
    return ij[:, 0], ij[:, 1], ok


def rasterise(xy: np.ndarray, origin: np.ndarray, shape: tuple[int, int], resolution: float) -> np.ndarray:
    """(H, W) bool: the cells that world points (N, 2) fall in (row = y); points off the grid are dropped."""
    occ = np.zeros(shape, bool)
    ij = np.rint((np.asarray(xy, float) - origin) / resolution).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
    occ[ij[ok, 1], ij[ok, 0]] = True
    return occ


def fit_planar(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(4, 4) the rotation about z and translation that best fit positions (N, 3) `estimated` onto `true`, in
    x, y by least squares (Umeyama, without scale), in z by the mean offset."""
    a, b = estimated[:, :2], true[:, :2]
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    r = (u @ vt).T
    if np.linalg.det(r) < 0:  # a reflection: the positions are (nearly) on a line, and any yaw about it fits
        vt[-1] *= -1
        r = (u @ vt).T
    T = np.eye(4)
    T[:2, :2] = r
    T[:2, 3] = cb - r @ ca
    T[2, 3] = float(np.mean(true[:, 2] - estimated[:, 2]))
    return T


def default_map_cache() -> Path:
    """Where episodes run without a map folder (run_episode called directly) keep their prior maps."""
    return Path(tempfile.gettempdir()) / "sogm-prior-maps"


def cache_path(cache: Path, seed: int, preset: str, frames: int) -> Path:
    return Path(cache) / f"{preset}_{int(seed):05d}_{int(frames)}.npz"


def prior_map(cache: Path, seed: int, preset: str = "vlp32", frames: int = 400) -> PriorMap:
    """The world's prior map from the cache, built first (and cached) if it is not there."""
    path = cache_path(cache, seed, preset, frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    if (found := _read(path)) is not None:
        return found
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another process building this map: wait for it, then read it
        try:
            if (found := _read(path)) is not None:
                return found
            for stale in path.parent.glob(f".mapping-{path.stem}-*"):  # a builder killed outright left it
                shutil.rmtree(stale, ignore_errors=True)
            built = build_prior_map(seed, preset, frames, path.parent)
            save_npz(path, points=built.points, height=built.height, meta=np.array(json.dumps(built.meta)),
                     **{f"truth_{k}": v for k, v in built.truth.items()})
            return built
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _read(path: Path) -> PriorMap | None:
    """The cached map, None where there is none or it is of another version; a clear error for a corrupt file."""
    if not path.exists():
        return None
    try:
        with np.load(path) as d:
            meta = json.loads(str(d["meta"]))
            if meta.get("version") != PRIOR_MAP_VERSION:
                return None
            truth = {k[len("truth_"):]: d[k] for k in d.files if k.startswith("truth_")}
            return PriorMap(d["points"], d["height"], meta, truth)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        raise SogmError(f"corrupt prior map ({e}); delete it to rebuild it", path) from None


def build_prior_map(seed: int, preset: str, frames: int, workdir: Path) -> PriorMap:
    """Simulate the world's mapping session (`frames` sweeps), annotate it, and keep its permanent map, moved
    into the simulator's world frame (see the module doc). The mapping log lives in a temporary folder of
    `workdir` and is deleted."""
    key = cache_path(workdir, seed, preset, frames).stem
    with tempfile.TemporaryDirectory(prefix=f".mapping-{key}-", dir=workdir) as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        log = simulate(Path(tmp) / "log", sessions=1, frames=frames, seed=seed, preset=preset,
                       crowd=MAPPING_CROWD, progress=False)
        t1, c1 = time.perf_counter(), time.process_time()
        annotate_log(log, workers=1, progress=False)
        t2, c2 = time.perf_counter(), time.process_time()
        session = log.map_session()
        estimated, true = annotation_poses(log, session.id), session.gt_poses()
        T = fit_planar(estimated[:, :3, 3], true[:, :3, 3])
        arrays = load_map(log)
        seen = _sweeps_with_returns(log, session.id, arrays["permanent_keys"])
        points = arrays["permanent_points"][seen >= MIN_SWEEPS].astype(np.float64)
        floor = GroundModel.from_arrays(arrays).height_at(points[:, :2])
        fit_error = np.hypot(*((estimated[:, :3, 3] @ T[:3, :3].T + T[:3, 3]) - true[:, :3, 3])[:, :2].T)
        meta = {"version": PRIOR_MAP_VERSION, "seed": int(seed), "preset": preset, "frames": int(frames),
                "people": int(session.meta.get("people", 0)), "simulate_s": round(t1 - t0, 3),
                "annotate_s": round(t2 - t1, 3), "simulate_cpu_s": round(c1 - c0, 3),
                "annotate_cpu_s": round(c2 - c1, 3), "map_to_world": T.tolist(),
                "trajectory_error_mean_m": float(fit_error.mean()), "trajectory_error_max_m": float(fit_error.max()),
                "points": int(len(points)), "dropped_brief": int((seen < MIN_SWEEPS).sum())}
        with np.load(session.root / "gt" / "agents.npz") as agents:
            truth = {"robot_xy": true[:, :2, 3], "people_xy": agents["xy"], "people_radius": agents["radius"]}
    world = points @ T[:3, :3].T + T[:3, 3]
    return PriorMap(world.astype(np.float32), (points[:, 2] - floor).astype(np.float32), meta, truth)


def _sweeps_with_returns(log, session_id: str, keys: np.ndarray) -> np.ndarray:
    """(K,) how many of the session's sweeps returned from each map voxel (the annotation's occupancy statistics,
    annotation/<id>/trace.npz)."""
    with np.load(session_dir(log, session_id) / "trace.npz") as d:
        trace = SessionTrace.from_arrays(d)
    at = lookup(trace.keys, keys)
    return np.where(at >= 0, trace.hits[np.maximum(at, 0)], 0)


def true_map(world: World, spacing: float = 0.1) -> PriorMap:
    """The session's true 3D structure (every permanent and movable surface, the floor left out as it is out of
    the annotation's map), sampled about every `spacing` m: what map_source "true" registers sweeps against."""
    import open3d as o3d  # slow to import; the simulator has loaded it already

    meshes = world.meshes_by_label()
    parts = []
    for label in (Label.PERMANENT, Label.MOVABLE):
        v, f, _ = meshes[int(label)]
        if len(f) == 0:
            continue
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, np.float64)),
                                         o3d.utility.Vector3iVector(np.asarray(f, np.int32)))
        n = max(int(mesh.get_surface_area() / spacing ** 2), 1)
        cloud = mesh.sample_points_uniformly(n).voxel_down_sample(spacing)
        parts.append(np.asarray(cloud.points))
    points = np.vstack(parts) if parts else np.zeros((0, 3))
    return PriorMap(points.astype(np.float32), points[:, 2].astype(np.float32), {"source": "true"})
