"""Training samples: 3 merged lidar frames around the robot and their future SOGM, and a sampler.

A sample at frame i (stamp s_i):
    points    (N, 3) float32   frames at s_i - 0.2, s_i - 0.1, s_i moved into the sensor frame at s_i with the
                               poses of `source`, kept within grid.radius (horizontal; before the augmentation's
                               noise), each frame grid-subsampled at `input_dl` (the KP-FCNN's first cell; one
                               point per voxel and frame)
    features  (N, 3) float32   one-hot frame index, column 0 = oldest frame, last column = current frame
    labels3d  (N,)   int64     sogm.core.classes.Label of each point (0 uncertain is ignored by the losses)
    occupancy (3, H, W) float32 per frame, log1p of its occupied grid.dl voxels in each cell (merge_window),
                               then one grid per grid.history_steps sweep (empty where that sweep does not exist),
                               then with grid.track_velocity the tracked (vx, vy) in m/s (sogm.labels.tracks)
    sogm      (41, 3, H, W)    float32 target (sogm.labels.sogm_labels.load_sogm of `target_source`)
    future_valid (41,) bool    steps whose future frame exists (frames near a session end have fewer)
    meta      dict             log root, session id, frame index, stamp, input_times (the merged sweeps'
                               stamps, s before the current one)
Only frames whose input frames exist (within half a dt of their stamps) are samples; frames with a partial
future are kept (mask the loss with future_valid) unless full_future_only.

Augmentation (train only): one random z-rotation, x-flip, scale and point noise per sample, applied to the
points (before subsampling and counting) and to every grid of the target through the same 2 x 2 map (grids
resampled bilinearly; cells that the rotation brings in from outside the original square are 0).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.data.log import Log
from sogm.labels.sogm_labels import (
    build_sogm_labels,
    load_sogm,
    read_cached,
    source_available,
    source_labels,
    source_poses,
)
from sogm.labels.tracks import build_tracks, frame_tracks, sensor_velocity_grid

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AugmentConfig:
    rotate: bool = True  # uniform z-rotation in [0, 2 pi)
    flip_prob: float = 0.5  # probability of x -> -x
    scale: tuple[float, float] = (0.99, 1.01)
    noise_std: float = 0.005  # m, Gaussian noise on the points only
    track_dropout: float = 0.0  # probability that the tracked velocities (grid.track_velocity) are all zeroed


def grid_subsample_indices(points: np.ndarray, dl: float) -> np.ndarray:
    """Index of one point per voxel of size dl (the first in the input order), sorted. points: (N, 3)."""
    ijk = [np.floor(points[:, c] / dl).astype(np.int64) for c in range(3)]
    return first_of_each(*dense_keys(ijk))


def dense_keys(ijk: list[np.ndarray]) -> tuple[np.ndarray, int]:
    """Integer coordinates (one (N,) array per axis) -> one key per row in [0, span) and the span (the product of
    the axes' ranges), equal exactly when the rows are equal."""
    key, span = np.zeros(len(ijk[0]), np.int64), 1
    for c in ijk:
        lo, hi = (int(c.min()), int(c.max())) if len(c) else (0, 0)
        key = key * (hi - lo + 1) + (c - lo)
        span *= hi - lo + 1
    return key, span


def first_of_each(keys: np.ndarray, span: int) -> np.ndarray:
    """Sorted index of the first occurrence of every distinct key in [0, span). Through a dense table of the
    span where it is small (a bounded crop: ~4x faster than np.unique's sort), else np.unique."""
    n = len(keys)
    if span > max(8 * n, 1 << 16):
        return np.sort(np.unique(keys, return_index=True)[1])
    first = np.full(span, n, np.int64)
    np.minimum.at(first, keys, np.arange(n))
    return np.sort(first[first < n])


def augmentation_matrix(rng: np.random.Generator, cfg: AugmentConfig) -> tuple[np.ndarray, float]:
    """A random 2 x 2 map of (x, y) (rotation @ flip, times the scale) and the scale (which also scales z)."""
    theta = rng.uniform(0, 2 * np.pi) if cfg.rotate else 0.0
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    flip = np.diag([-1.0 if rng.random() < cfg.flip_prob else 1.0, 1.0])
    scale = rng.uniform(*cfg.scale)
    return scale * rot @ flip, scale


def transform_grids(grids: torch.Tensor, a: np.ndarray, grid: GridConfig) -> torch.Tensor:
    """Resample grids (..., H, W) so that the content at sensor (x, y) moves to a @ (x, y).

    Normalised grid_sample coordinates (align_corners=True) are proportional to (x, y) with the same factor on
    both axes (the robot in the centre cell), so the sampling map is simply a^-1.
    """
    shape = grids.shape
    flat = grids.reshape(1, -1, shape[-2], shape[-1])
    inv = torch.as_tensor(np.linalg.inv(a), dtype=flat.dtype)
    theta = torch.cat([inv, torch.zeros(2, 1, dtype=flat.dtype)], dim=1)[None]
    sample_at = F.affine_grid(theta, list(flat.shape), align_corners=True)
    out = F.grid_sample(flat, sample_at, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(shape).clamp_(0, 1)


def _nearest_frames(stamps: np.ndarray, want: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    j = np.clip(np.searchsorted(stamps, want), 0, len(stamps) - 1)
    prev = np.clip(j - 1, 0, len(stamps) - 1)
    j = np.where(np.abs(stamps[prev] - want) < np.abs(stamps[j] - want), prev, j)
    return j, np.abs(stamps[j] - want) <= tolerance


def _window(stamps: np.ndarray, i: int, grid) -> np.ndarray | None:
    """Frame indices of the sweeps frame i reads (grid.window_steps, oldest first), by stamp: the sweep nearest
    each step's time within half a step, whatever the lidar's rate; -1 for a missing history sweep (an empty
    grid). None when a merged input sweep is missing (a gap, the session's start, a lidar slower than 1 / dt)."""
    j, ok = _nearest_frames(stamps, stamps[i] - np.asarray(grid.window_steps, float) * grid.dt, 0.5 * grid.dt)
    n_in = grid.n_input_frames
    if not ok[-n_in:].all() or len(np.unique(j[-n_in:])) != n_in:
        return None
    return np.where(ok, j, -1)


def window_frames(stamps: np.ndarray, i: int, grid, where) -> list[int]:
    """The sweeps a prediction at frame i reads, chosen as in training (`_window`); a missing merged input sweep
    -> SogmError naming `where`."""
    w = _window(stamps, i, grid)
    if w is None:
        n_in = grid.n_input_frames
        raise SogmError(f"frame {i} has no sweep within {0.5 * grid.dt:g} s of each of the {n_in - 1} steps of "
                        f"{grid.dt:g} s before it (the run's input window; a gap, the session's start, or a lidar "
                        f"slower than {1 / grid.dt:g} Hz)", where)
    return w.tolist()


def _in_current_frame(cloud: np.ndarray, rel: np.ndarray, xy_map: np.ndarray | None, z_scale: float) -> np.ndarray:
    # float32 (the network's precision; the frames are in a local sensor frame, so nothing is far from 0)
    p = np.asarray(cloud, np.float32) @ rel[:3, :3].T.astype(np.float32) + rel[:3, 3].astype(np.float32)
    if xy_map is not None:
        p[:, :2] = p[:, :2] @ np.asarray(xy_map, np.float32).T
        p[:, 2] *= np.float32(z_scale)
    return p


def _column_occupancy(p: np.ndarray, grid: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    """-> indices of the points within grid.radius, (H * W) count of grid.dl voxels holding a point per cell."""
    h = grid.size
    keep = np.flatnonzero(np.square(p[:, 0]) + np.square(p[:, 1]) < np.float32(grid.radius) ** 2)
    # voxels whose (x, y) extent is exactly a grid cell (cells are centred on multiples of dl)
    cols = np.round(p[keep, 0] / grid.dl).astype(np.int64) + h // 2
    rows = np.round(p[keep, 1] / grid.dl).astype(np.int64) + h // 2
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < h)
    z = np.floor(p[keep[inside], 2] / grid.dl).astype(np.int64)
    voxel, span = dense_keys([rows[inside] * h + cols[inside], z])
    first = first_of_each(voxel, span)
    return keep, np.bincount((rows[inside] * h + cols[inside])[first], minlength=h * h)


def merge_window(clouds: Sequence[np.ndarray], to_current: np.ndarray, grid: GridConfig, input_dl: float | None,
                 xy_map: np.ndarray | None = None, z_scale: float = 1.0):
    """The network input of one window of frames (oldest first), in the current sensor frame.

    clouds: per frame (n_f, 3) points in its own sensor frame; to_current: (F, 4, 4) frame -> current sensor.
    xy_map, z_scale: an augmentation (augmentation_matrix) applied before anything is counted or subsampled.
    Each frame is cropped to grid.radius (horizontal). Its occupancy is, per grid cell, the number of grid.dl
    voxels of the cell's column that hold a point (a column's height in voxels). The network's points are the
    first point of each input_dl voxel (None: every point).
    -> points (N, 3) float32, frame index (N,) int64, source (N,) index of each point in the concatenated clouds
    (to pick its label), occupancy (F, H, W) float32 log1p(count).
    """
    h = grid.size
    pts, idx, src = [], [], []
    occupancy = np.zeros((len(clouds), h * h), np.float32)
    start = 0
    for f, (cloud, rel) in enumerate(zip(clouds, to_current)):
        p = _in_current_frame(cloud, rel, xy_map, z_scale)
        keep, occupancy[f] = _column_occupancy(p, grid)
        if input_dl:
            keep = keep[grid_subsample_indices(p[keep], input_dl)]
        pts.append(p[keep])
        idx.append(np.full(len(keep), f, np.int64))
        src.append(start + keep)
        start += len(cloud)
    return (np.concatenate(pts), np.concatenate(idx), np.concatenate(src),
            np.log1p(occupancy).reshape(len(clouds), h, h))


def history_occupancy(clouds: Sequence[np.ndarray | None], to_current: Sequence[np.ndarray | None],
                      grid: GridConfig, xy_map: np.ndarray | None = None, z_scale: float = 1.0) -> np.ndarray:
    """The occupancy grids (F, H, W) of the history sweeps (grid.history_steps), as merge_window counts them;
    a sweep given as None (before the session began) is an empty grid."""
    h = grid.size
    occupancy = np.zeros((len(clouds), h * h), np.float32)
    for f, (cloud, rel) in enumerate(zip(clouds, to_current)):
        if cloud is not None:
            occupancy[f] = _column_occupancy(_in_current_frame(cloud, rel, xy_map, z_scale), grid)[1]
    return np.log1p(occupancy).reshape(len(clouds), h, h)


def warn_skipped_sweeps(skipped: dict[str, list]) -> None:
    """One warning line for the sweeps a dataset's sessions left out as unreadable ({LOG/ID: [(file, problem)]})."""
    if skipped:
        per = ", ".join(f"{Log.short_name(k)}: {len(v)}" for k, v in skipped.items())
        logger.warning(f"dataset: {sum(map(len, skipped.values()))} sweeps skipped, empty or unreadable ({per}): "
                       f"no sample reads them, as if they had not been recorded")


class SOGMDataset(torch.utils.data.Dataset):
    """Samples of every usable frame of the chosen sessions (see the module docstring for an item's fields).

    logs: Log objects or roots. source: labels and poses of the inputs ("annotation" or "gt").
    target_source: labels of the target SOGM (default: source). sessions: the sessions to use, as Log.select
    reads them (default: every session of each log that has labels of both sources). The SOGM caches are built
    on construction if missing. Sweeps that cannot be read are left out of their sessions (Session.skipped): no
    sample reads them, and `skipped_sweeps` lists them per session.
    """

    def __init__(self, logs: Sequence[Log | str | Path] | Log | str | Path, source: str = "annotation",
                 grid: GridConfig = GridConfig(), augment: bool = False, sessions: Sequence[str] | None = None,
                 seed: int = 0, *, target_source: str | None = None, input_dl: float | None = 0.12,
                 full_future_only: bool = False, augment_config: AugmentConfig = AugmentConfig(),
                 progress: bool = False):
        if isinstance(logs, (Log, str, Path)):
            logs = [logs]
        self.logs = [lg if isinstance(lg, Log) else Log(lg) for lg in logs]
        self.source, self.target_source = source, target_source or source
        self.grid, self.augment, self.seed, self.input_dl = grid, augment, seed, input_dl
        self.augment_config = augment_config
        self.epoch = 0
        self._sessions: list[tuple[Log, str, np.ndarray]] = []  # (log, sid, poses)
        self._session_objs = []  # Session per slot: it caches its frame list (no directory scan per item)
        self._tracks = []  # per slot: the session's tracked points (build_tracks), with grid.track_velocity
        # LOG/ID (Log.session_key) -> (file, problem) of the sweeps left out as unreadable (Session.skipped)
        self.skipped_sweeps: dict[str, list[tuple[str, str]]] = {}
        index: list[tuple[int, int, np.ndarray]] = []  # (session slot, frame i, input frame indices)
        skipped: list[str] = []  # sessions without one full input window
        for log in self.logs:
            if sessions is None:
                sids = [s for s in log.session_ids()
                        if source_available(log, s, self.source) and source_available(log, s, self.target_source)]
            else:
                sids = log.select(sessions)
            for sid in sids:
                for src in {self.source, self.target_source}:
                    build_sogm_labels(log, sid, source=src, grid=grid, progress=progress)
                session = log.session(sid)
                stamps = session.stamps
                if session.skipped:
                    self.skipped_sweeps[log.session_key(sid)] = session.skipped
                poses = source_poses(log, sid, self.source)
                slot = len(self._sessions)
                self._sessions.append((log, sid, poses))
                self._session_objs.append(session)
                self._tracks.append(build_tracks(log, sid, self.source, progress=progress)
                                    if grid.track_velocity else None)
                n_in = grid.n_input_frames
                windows = 0  # frames with a full input window
                for i in range(len(stamps)):
                    w = _window(stamps, i, grid)
                    if w is None:
                        continue
                    windows += 1
                    if full_future_only and not self._valid(log, sid, i).all():
                        continue
                    index.append((slot, i, w[-n_in:], w[:-n_in]))  # history -1: no sweep then
                if not windows and len(stamps) >= grid.n_input_frames:
                    spacing = float(np.median(np.diff(stamps)))  # e.g. a 5 Hz lidar: no sweep 0.1 s back
                    skipped.append(f"{session.root} (median frame spacing {spacing:.3g} s)")
        if sessions is not None:
            missing = [s for s in sessions if not any(lg.select([s]) for lg in self.logs)]
            if missing:
                raise SogmError(f"session(s) {', '.join(missing)} not found in "
                                f"{', '.join(str(lg.root) for lg in self.logs)}")
        warn_skipped_sweeps(self.skipped_sweeps)
        if skipped:
            why = (f"no frame has a sweep within {0.5 * grid.dt:g} s of each of the {grid.n_input_frames - 1} steps "
                   f"of {grid.dt:g} s before it (the input window needs a lidar of at least {1 / grid.dt:g} Hz)")
            if not index:
                raise SogmError(f"{why}: {'; '.join(skipped)}")
            logger.warning(f"sessions skipped, {why}: {'; '.join(skipped)}")
        if not index:
            raise SogmError(f"no usable frames (need {grid.n_input_frames} consecutive frames and labels of source "
                            f"{self.source!r}) in {', '.join(str(lg.root) for lg in self.logs)}")
        self._index = index

    def _valid(self, log: Log, sid: str, i: int) -> np.ndarray:
        return load_sogm(log, sid, i, self.target_source, self.grid, return_valid=True)[1]

    def __len__(self) -> int:
        return len(self._index)

    def set_epoch(self, epoch: int) -> None:
        """Augmentations depend on (seed, epoch, index) only, so any number of workers gives the same samples."""
        self.epoch = epoch

    def frame_ids(self) -> list[tuple[str, str, int]]:
        """(log root, session id, frame index) of every sample, in order."""
        return [(str(self._sessions[s][0].root), self._sessions[s][1], i) for s, i, _, _ in self._index]

    def __getitem__(self, k: int) -> dict:
        slot, i, frames, history = self._index[k]
        log, sid, poses = self._sessions[slot]
        session = self._session_objs[slot]
        clouds, labels = [], []
        for j in frames:
            frame = session.read_frame(int(j))
            lab = source_labels(log, sid, int(j), self.source, session)
            if len(lab) != len(frame):
                raise SogmError(f"{len(lab)} labels for {len(frame)} points", session.frame_path(int(j)))
            clouds.append(frame.points)
            labels.append(lab)
        to_current = np.linalg.inv(poses[i]) @ poses[frames]
        sogm, valid = load_sogm(log, sid, i, self.target_source, self.grid, return_valid=True)
        sogm = torch.from_numpy(sogm)
        xy_map, scale, rng = None, 1.0, None
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, k])
            xy_map, scale = augmentation_matrix(rng, self.augment_config)
            sogm = transform_grids(sogm, xy_map, self.grid)
        points, frame_idx, source, occupancy = merge_window(clouds, to_current, self.grid, self.input_dl,
                                                            xy_map, scale)
        if len(history):
            past = [session.read_frame(int(j)).points if j >= 0 else None for j in history]
            rel = [np.linalg.inv(poses[i]) @ poses[j] if j >= 0 else None for j in history]
            occupancy = np.concatenate([occupancy, history_occupancy(past, rel, self.grid, xy_map, scale)])
        if self.grid.track_velocity:
            xy, v = frame_tracks(self._tracks[slot], i)
            velocity = sensor_velocity_grid(xy, v, poses[i], self.grid, xy_map)
            drop = self.augment_config.track_dropout
            if rng is not None and drop > 0 and rng.random() < drop:
                velocity[:] = 0.0
            occupancy = np.concatenate([occupancy, velocity])
        if rng is not None:
            points += rng.normal(0, self.augment_config.noise_std, points.shape).astype(np.float32)
        labels = np.concatenate(labels)[source].astype(np.int64)
        features = np.eye(self.grid.n_input_frames, dtype=np.float32)[frame_idx]
        return {"points": torch.from_numpy(np.ascontiguousarray(points)), "features": torch.from_numpy(features),
                "labels3d": torch.from_numpy(labels), "occupancy": torch.from_numpy(occupancy), "sogm": sogm,
                "future_valid": torch.from_numpy(valid),
                "meta": {"log": str(log.root), "session": sid, "frame": int(i),
                         "stamp": float(session.stamps[i]), "source": self.source,
                         # the merged input sweeps' stamps, s before this one (a real lidar's jitter included)
                         "input_times": (session.stamps[frames] - session.stamps[i]).tolist()}}

    def has_dynamic(self) -> np.ndarray:
        """(len,) bool: samples whose target holds dynamic occupancy at any valid step (reads the cache only)."""
        out = np.zeros(len(self), bool)
        for k, (slot, i, _, _) in enumerate(self._index):
            log, sid, _ = self._sessions[slot]
            d = read_cached(log, sid, i, self.target_source, self.grid)  # the raw counts: no float expansion
            out[k] = d["dynamic"][d["valid"].astype(bool)].max() > 0
        return out


def dynamic_weighted_sampler(dataset: SOGMDataset, weight: float = 20.0, num_samples: int | None = None,
                             seed: int = 0) -> torch.utils.data.WeightedRandomSampler:
    """Draw samples with replacement, frames whose future holds dynamic occupancy `weight` times more often."""
    w = np.where(dataset.has_dynamic(), float(weight), 1.0)
    generator = torch.Generator().manual_seed(seed)
    return torch.utils.data.WeightedRandomSampler(torch.from_numpy(w), num_samples or len(dataset),
                                                  replacement=True, generator=generator)

