"""SOGM labels: labelled points of a session -> (41, 3, H, W) grids around the robot, cached per frame.

For frame i (stamp s_i) the grid is expressed in the sensor frame at s_i (GridConfig: row = y, col = x,
cell (r, c) centred at x = (c - H//2) dl, y = (r - H//2) dl). Step k (k = 0 .. 40) holds the labelled
points of the frame whose stamp is nearest s_i + k dt, moved into frame i with the poses of the source:
    dynamic channel, per step:    min(count, 10) / 10            (docs/pipeline.md, "The SOGM grid")
    permanent / movable channels: the same per-step value averaged over the valid steps (they do not move).
Before counting, each frame's points are grid-subsampled in world (x, y) at `sub_dl` (dl / 3 by default), so a
count measures how much of a cell is covered, not the lidar density (which falls with range): a fully covered
cell holds ~9 sub-cells -> 0.9. With annotation labels, static points outnumbered by dynamic ones within
`dynamic_clearance` (0.3 m) are relabelled dynamic first (a person the annotation labelled in part static).
Dynamic points within `dynamic_clearance` of static points of the same frame are dropped, and isolated dynamic
cells (no dynamic neighbour in their 3 x 3 x 3 (t, y, x) block) are removed as pepper noise. Per-point sweep
times are not used: a frame's points all belong to its stamp.

Frames near the end of a session (or after a dropped frame) lack some future stamps: such steps are False in
the per-frame `valid` mask (their dynamic channel is 0); the static average uses the valid steps only.
Step 0 is always valid.

Cache: <log>/sogm/<session-id>/<source>/frame_<i:06d>.npz (static float16 (2, H, W), dynamic counts uint8
(41, H, W), valid bool (41,)), and params.json (the settings the cache was built with, and the sweeps skipped).
Frame i is the session's i-th readable frame: sweeps that cannot be read are left out of the session
(sogm.data.log.Session.skipped), as if not recorded. Every file is written
atomically; a rerun skips the frames already there; different settings, or changed source labels (a new
annotation: see source_fingerprint), rebuild the session.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.spatial import cKDTree
from tqdm import tqdm

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.core.io import save_npz, write_json
from sogm.data.annotation import annotation_labels, annotation_poses, is_annotated
from sogm.data.log import Log, Session

SOURCES = ("annotation", "gt")
COUNT_CLIP = 10  # docs/pipeline.md, "The SOGM grid": the dynamic value is min(count, 10) / 10
CACHE_VERSION = 1


@dataclass(frozen=True)
class LabelParams:
    """Settings of the label building beyond the grid itself."""

    sub_dl_ratio: float = 1 / 3  # world (x, y) subsampling cell = dl * ratio, before counting
    dynamic_clearance: float = 0.3  # m; dynamic points this close to static ones are dropped
    # annotation only (simulator truth has no mislabelled points): a static point with more dynamic than static
    # points within dynamic_clearance is taken as part of the dynamic object around it, and relabelled so
    relabel_static_islands: bool = True
    remove_pepper: bool = True  # drop dynamic cells without a dynamic neighbour in (t, y, x)
    z_min: float = -3.0  # m in the sensor frame; points outside [z_min, z_max] are ignored
    z_max: float = 2.5  # (ceilings, overhangs above the robot's reach)
    stamp_tolerance: float = 0.5  # in units of dt: a future step needs a frame this close to its stamp


def _check_source(source: str) -> None:
    if source not in SOURCES:
        raise SogmError(f"SOGM label source must be one of {SOURCES}, got {source!r}")


def cache_dir(log: Log, session_id: str, source: str) -> Path:
    return log.sogm_dir / session_id / source


def _frame_file(log: Log, session_id: str, source: str, i: int) -> Path:
    return cache_dir(log, session_id, source) / f"frame_{i:06d}.npz"


def source_available(log: Log, session_id: str, source: str) -> bool:
    """Whether the session has labels of this source (gt/ from the simulator, a finished `sogm annotate`)."""
    _check_source(source)
    if source == "gt":
        return log.session(session_id).has_gt()
    return is_annotated(log, session_id)


def source_poses(log: Log, session_id: str, source: str) -> np.ndarray:
    """(N, 4, 4) T_world_sensor of every frame: annotation poses or simulator truth."""
    _check_source(source)
    session = log.session(session_id)
    if source == "gt":
        poses = session.gt_poses()
        if poses is None:
            raise SogmError("session has no gt/poses.txt (gt SOGM labels need simulator truth)", session.root / "gt")
        return poses
    return np.asarray(annotation_poses(log, session_id), np.float64)


def source_labels(log: Log, session_id: str, i: int, source: str, session: Session | None = None) -> np.ndarray:
    """(N_i,) uint8 Label of every point of frame i, index-aligned with the frame. `session`: the session's
    Session, when the caller holds one (its frame list is not read again)."""
    _check_source(source)
    session = session if session is not None else log.session(session_id)
    if source == "gt":
        labels = session.gt_labels(i)
        if labels is None:
            raise SogmError(f"no gt labels for frame {i}", session.root / "gt" / "labels")
        return labels
    return np.asarray(annotation_labels(log, session_id, i, session))


def source_fingerprint(log: Log, session_id: str, source: str) -> str:
    """A hash of the files that say which labels and poses a source holds (annotation report + poses, or the
    simulator's true poses), so that re-annotating a session invalidates its cached SOGMs."""
    if source == "gt":
        files = [log.session(session_id).root / "gt" / "poses.txt"]
    else:
        files = [log.annotation_dir / session_id / "report.json", log.annotation_dir / session_id / "poses.txt"]
    h = hashlib.sha1()
    for f in files:
        h.update(f.read_bytes() if f.exists() else b"-")
    return h.hexdigest()


def label_grid(grid: GridConfig | dict) -> dict:
    """The grid settings the labels depend on, as params.json holds them: all but the network's input window
    (n_input_frames, history_steps, track_velocity), so runs with other windows share one cache (older caches recorded
    n_input_frames; it is dropped)."""
    d = asdict(grid) if isinstance(grid, GridConfig) else dict(grid)
    d.pop("n_input_frames", None)
    d.pop("history_steps", None)
    d.pop("track_velocity", None)
    return json.loads(json.dumps(d))  # through JSON, as params.json reads back (tuples become lists)


def _params_dict(grid: GridConfig, params: LabelParams, source: str, n_frames: int, fingerprint: str,
                 skipped: list[str] = ()) -> dict:
    """params.json: what the cache was built with; `skipped`, the sweeps left out as unreadable (recorded only
    where there are some, so that caches of clean sessions read as before)."""
    d = {"version": CACHE_VERSION, "grid": label_grid(grid), "params": asdict(params), "source": source,
         "n_frames": n_frames, "source_fingerprint": fingerprint}
    if skipped:
        d["skipped_frames"] = list(skipped)
    return json.loads(json.dumps(d))


# ---- per-frame point sets ----------------------------------------------------------------------------------
def _frame_points_world(points: np.ndarray, labels: np.ndarray, pose: np.ndarray, grid: GridConfig,
                        params: LabelParams, where: Path, relabel_islands: bool = False) -> tuple[np.ndarray,
                                                                                                np.ndarray]:
    """Labelled points of one frame -> subsampled world points (M, 3) float32 and channel index (M,) int8.

    Channel 0 permanent, 1 movable, 2 dynamic. Ground and uncertain points are not part of the SOGM.
    relabel_islands: apply params.relabel_static_islands (annotation labels only).
    """
    if len(labels) != len(points):
        raise SogmError(f"{len(labels)} labels for {len(points)} points", where)
    channel = np.full(len(labels), -1, np.int8)
    channel[labels == Label.PERMANENT] = 0
    channel[labels == Label.MOVABLE] = 1
    channel[labels == Label.DYNAMIC] = 2
    keep = (channel >= 0) & (points[:, 2] >= params.z_min) & (points[:, 2] <= params.z_max)
    pts = points[keep].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    channel = channel[keep]
    if len(pts) == 0:
        return pts, channel
    # grid subsampling in world (x, y), one representative per (sub-cell, channel)
    sub = grid.dl * params.sub_dl_ratio
    key = np.column_stack([np.floor(pts[:, :2] / sub).astype(np.int64), channel])
    _, first = np.unique(pack_keys(key), return_index=True)
    pts, channel = pts[first], channel[first]
    dyn = channel == 2
    if relabel_islands and params.dynamic_clearance > 0 and dyn.any() and (~dyn).any():
        # The annotation often labels a few points of a person permanent or movable (a standing person's spot
        # was seen occupied in part of the session). The clearance below would then drop the whole person;
        # where the static points are outnumbered by dynamic ones around them they are that person instead.
        r, sta = params.dynamic_clearance, np.flatnonzero(~dyn)
        n_dyn = cKDTree(pts[dyn, :2]).query_ball_point(pts[sta, :2], r, return_length=True)
        n_sta = cKDTree(pts[sta, :2]).query_ball_point(pts[sta, :2], r, return_length=True)
        flip = sta[n_dyn > n_sta]
        if len(flip):
            channel[flip] = 2
            _, first = np.unique(pack_keys(np.column_stack([key[first][:, :2], channel])), return_index=True)
            pts, channel = pts[first], channel[first]
            dyn = channel == 2
    if params.dynamic_clearance > 0 and dyn.any() and (~dyn).any():
        d, _ = cKDTree(pts[~dyn, :2]).query(pts[dyn, :2], distance_upper_bound=params.dynamic_clearance)
        drop = np.zeros(len(pts), bool)
        drop[np.flatnonzero(dyn)[np.isfinite(d)]] = True
        pts, channel = pts[~drop], channel[~drop]
    return pts.astype(np.float32), channel


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """Integer rows (N, k) -> one int64 per row, equal exactly when the rows are equal (1-D unique is far
    faster than unique over rows)."""
    keys = keys - keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) >= 2.0**62:
        raise SogmError(f"voxel keys span {span.tolist()}: too large to pack (points far from the origin?)")
    out = np.zeros(len(keys), np.int64)
    for k in range(keys.shape[1]):
        out = out * span[k] + keys[:, k]
    return out


def future_frame_indices(stamps: np.ndarray, i: int, grid: GridConfig, tolerance: float) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
    """Frame index nearest each stamp s_i + k dt (k = 0 .. n_future) and whether it is within tolerance * dt.

    -> indices (41,) int64, valid (41,) bool.
    """
    want = stamps[i] + np.arange(grid.n_steps) * grid.dt
    j = np.clip(np.searchsorted(stamps, want), 0, len(stamps) - 1)
    prev = np.clip(j - 1, 0, len(stamps) - 1)
    j = np.where(np.abs(stamps[prev] - want) < np.abs(stamps[j] - want), prev, j)
    valid = np.abs(stamps[j] - want) <= tolerance * grid.dt
    valid &= j >= i  # never look into the past
    valid[0] = True
    j[0] = i
    return j, valid


def render_counts(points: np.ndarray, channel: np.ndarray, step: np.ndarray, n_steps: int,
                  grid: GridConfig) -> np.ndarray:
    """Points in the sensor frame (M, >= 2: x, y first), channel (M,), step (M,) -> counts (n_steps, 3, H, W)."""
    h = grid.size
    half = h // 2
    c = np.round(points[:, 0] / grid.dl).astype(np.int64) + half
    r = np.round(points[:, 1] / grid.dl).astype(np.int64) + half
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < h)
    flat = ((step[inside] * 3 + channel[inside]) * h + r[inside]) * h + c[inside]
    return np.bincount(flat, minlength=n_steps * 3 * h * h).reshape(n_steps, 3, h, h)


def remove_pepper(dynamic: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Zero the dynamic cells (T, H, W) that have no occupied neighbour in their 3 x 3 x 3 block."""
    occ = (dynamic > 0) & valid[:, None, None]
    # separable box sum (27 x the mean filter), rounded back to integers
    block = np.rint(uniform_filter(occ.astype(np.float32), size=3, mode="constant") * 27).astype(np.int16)
    return np.where(occ & (block - occ == 0), 0, dynamic)


def frame_sogm(world_pts: list[np.ndarray], world_ch: list[np.ndarray], poses: np.ndarray, stamps: np.ndarray,
               i: int, grid: GridConfig, params: LabelParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The SOGM of frame i from the per-frame world points -> static (2, H, W) float32, dynamic counts
    (41, H, W) uint8 (clipped at 10), valid (41,) bool."""
    idx, valid = future_frame_indices(stamps, i, grid, params.stamp_tolerance)
    steps = np.flatnonzero(valid)
    pts = np.concatenate([world_pts[idx[k]] for k in steps])
    ch = np.concatenate([world_ch[idx[k]] for k in steps])
    step = np.repeat(steps, [len(world_pts[idx[k]]) for k in steps])
    inv = np.linalg.inv(poses[i])
    # only x, y are needed; float32 keeps the per-frame copies small (mm precision within km of the origin)
    local = pts @ inv[:2, :3].T.astype(np.float32) + inv[:2, 3].astype(np.float32)
    counts = np.minimum(render_counts(local, ch, step, grid.n_steps, grid), COUNT_CLIP).astype(np.uint8)
    static = counts[valid, :2].mean(axis=0, dtype=np.float32) / COUNT_CLIP
    dynamic = counts[:, 2]
    if params.remove_pepper:
        dynamic = remove_pepper(dynamic, valid)
    return static, dynamic.astype(np.uint8), valid


# ---- building and loading --------------------------------------------------------------------------------
def build_sogm_labels(log: Log | str | Path, session_id: str, source: str = "annotation",
                      grid: GridConfig = GridConfig(), progress: bool = True, params: LabelParams = LabelParams(),
                      force: bool = False) -> Path:
    """Build (or finish building) the SOGM labels of every frame of a session; returns the cache directory.

    Resumable: frames already cached with the same settings are skipped. Different settings (or force=True)
    rebuild the whole session.
    """
    log = log if isinstance(log, Log) else Log(log)
    _check_source(source)
    session = log.session(session_id)
    if not source_available(log, session_id, source):
        where = session.root / "gt" if source == "gt" else log.annotation_dir / session_id
        raise SogmError(f"no {source} labels for session {session_id!r} "
                        f"({'simulated logs only' if source == 'gt' else 'run sogm annotate first'})", where)
    stamps = session.stamps
    n = len(stamps)
    out = cache_dir(log, session_id, source)
    want = _params_dict(grid, params, source, n, source_fingerprint(log, session_id, source),
                        [name for name, _ in session.skipped])
    params_file = out / "params.json"
    have = None
    if params_file.exists():
        try:
            have = json.loads(params_file.read_text())
            have["grid"] = label_grid(have["grid"])
        except (json.JSONDecodeError, KeyError, TypeError):
            have = None
    if force or have != want:
        if out.exists():
            shutil.rmtree(out)
        write_json(params_file, want)  # written once: concurrent readers of a finished cache never see a rewrite
    todo = [i for i in range(n) if not _frame_file(log, session_id, source, i).exists()]
    if not todo:
        return out
    poses = source_poses(log, session_id, source)
    if len(poses) != n:
        raise SogmError(f"{len(poses)} {source} poses for {n} frames", session.root)
    # every frame any remaining frame needs: the frames themselves and their futures
    need = np.zeros(n, bool)
    for i in todo:
        idx, valid = future_frame_indices(stamps, i, grid, params.stamp_tolerance)
        need[idx[valid]] = True
    world_pts: list[np.ndarray] = [np.zeros((0, 3), np.float32)] * n
    world_ch: list[np.ndarray] = [np.zeros(0, np.int8)] * n
    bar = tqdm(np.flatnonzero(need), desc=f"sogm-labels {session_id} ({source}): reading", unit="frame",
               disable=not progress, leave=False)
    for j in bar:
        frame = session.read_frame(int(j))
        labels = source_labels(log, session_id, int(j), source, session)
        world_pts[j], world_ch[j] = _frame_points_world(frame.points, labels, poses[j], grid, params,
                                                        session.frame_path(int(j)),
                                                        params.relabel_static_islands and source == "annotation")
    for i in tqdm(todo, desc=f"sogm-labels {session_id} ({source})", unit="frame", disable=not progress):
        static, dynamic, valid = frame_sogm(world_pts, world_ch, poses, stamps, i, grid, params)
        save_npz(_frame_file(log, session_id, source, i), static=static.astype(np.float16), dynamic=dynamic,
                 valid=valid, stamp=np.float64(stamps[i]))
    return out


def read_cached(log: Log, session_id: str, i: int, source: str, grid: GridConfig) -> dict:
    """The raw cache entry of frame i: static (2, H, W) float16, dynamic counts (41, H, W) uint8, valid (41,)."""
    path = _frame_file(log, session_id, source, i)
    if not path.exists():
        raise SogmError(f"no cached SOGM labels for frame {i} (run `sogm sogm-labels {log.root} --source {source}`)",
                        path)
    params_file = cache_dir(log, session_id, source) / "params.json"
    try:
        built = json.loads(params_file.read_text())["grid"]
    except (OSError, json.JSONDecodeError, KeyError):
        raise SogmError("missing or corrupt params.json of the SOGM cache; rebuild it", params_file) from None
    if label_grid(built) != label_grid(grid):
        raise SogmError(f"SOGM cache built with grid {label_grid(built)}, requested {label_grid(grid)}; rebuild it",
                        params_file)
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in ("static", "dynamic", "valid")}
    except (OSError, ValueError, KeyError) as e:
        raise SogmError(f"corrupt SOGM cache file: {e}", path) from None
    h = grid.size
    if data["static"].shape != (2, h, h) or data["dynamic"].shape != (grid.n_steps, h, h):
        raise SogmError(f"SOGM cache shapes {data['static'].shape}, {data['dynamic'].shape} do not fit the grid", path)
    return data


def load_sogm(log: Log | str | Path, session_id: str, i: int, source: str = "annotation",
              grid: GridConfig = GridConfig(), return_valid: bool = False):
    """The cached SOGM of frame i -> (41, 3, H, W) float32 in [0, 1] (and its valid mask (41,) bool when
    return_valid). Axes [t, channel, row = y, col = x] in the sensor frame at frame i's stamp."""
    log = log if isinstance(log, Log) else Log(log)
    _check_source(source)
    d = read_cached(log, session_id, i, source, grid)
    h = grid.size
    sogm = np.empty((grid.n_steps, 3, h, h), np.float32)
    sogm[:, :2] = d["static"].astype(np.float32)[None]
    sogm[:, 2] = d["dynamic"].astype(np.float32) / COUNT_CLIP
    return (sogm, d["valid"].astype(bool)) if return_valid else sogm


def load_future_valid(log: Log | str | Path, session_id: str, i: int, source: str = "annotation",
                      grid: GridConfig = GridConfig()) -> np.ndarray:
    """(41,) bool: which steps of frame i's SOGM have a future frame."""
    log = log if isinstance(log, Log) else Log(log)
    return read_cached(log, session_id, i, source, grid)["valid"].astype(bool)


