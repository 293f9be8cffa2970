"""Baselines that map the same inputs as the network to (41, 3, H, W) occupancy probabilities.

Every method is a callable `method(samples: list[dict]) -> (B, 41, 3, H, W)` float32 tensor in [0, 1], over
samples of sogm.labels.samples.SOGMDataset (points in the current sensor frame, one-hot frame features,
labels3d = the input frames' labels: annotation labels on real logs).

- StaticWorld: the current occupancy (t = 0) repeated over the horizon. Permanent / movable cells from the
  points of the 3 input frames, dynamic cells from the current frame.
- ConstantVelocity: dynamic points of each input frame clustered by DBSCAN, the clusters tracked across the 3
  frames by a constant-velocity Kalman filter stepped by their stamps (Hungarian association with a gate), each
  cluster of the current frame shifted by its velocity times t and rendered with a Gaussian blur whose width
  follows the filter's predicted position covariance. Tracks whose speed is within 2 posterior standard
  deviations of 0 are taken as standing (velocity 0, velocity and acceleration noise scaled down by 0.1 m/s /
  2 m/s, so they stay sharp), speeds are capped at 2.5 m/s (merged or split clusters).
  Static channels as StaticWorld. (The T-RO paper's LinSOGM.) Settings: KalmanConfig; the two gates were chosen
  on simulated session s01_run (seed 0), the figures in benchmarks/RESULTS.md are on other sessions.
- TrackedVelocity: the current frame's dynamic cells moved at the velocity the session's tracker gives them
  (sogm.labels.tracks: the navigator's tracker run over the session's dynamic points, seconds of motion where
  ConstantVelocity reads 0.2 s): the navigator's LinSOGM on a network's own inputs.
- FutureSOGM: the annotation-derived future SOGM of the frame (sogm.labels.sogm_labels), i.e. the ceiling
  of a network trained on our labels. It reads the label cache, not the inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import gaussian_filter
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import DBSCAN

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.data.log import Log
from sogm.labels.sogm_labels import build_sogm_labels, load_sogm, source_poses
from sogm.labels.tracks import frame_tracks, sensor_velocity_grid, session_tracks


def occupancy(xy: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(M, 2) sensor-frame (x, y) -> (H, W) float32, 1 in every cell holding a point."""
    h, half = grid.size, grid.size // 2
    c = np.round(xy[:, 0] / grid.dl).astype(np.int64) + half
    r = np.round(xy[:, 1] / grid.dl).astype(np.int64) + half
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < h)
    out = np.zeros((h, h), np.float32)
    out[r[inside], c[inside]] = 1.0
    return out


def _split(sample: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pts = sample["points"].numpy() if torch.is_tensor(sample["points"]) else np.asarray(sample["points"])
    feats = sample["features"].numpy() if torch.is_tensor(sample["features"]) else np.asarray(sample["features"])
    lab = sample["labels3d"].numpy() if torch.is_tensor(sample["labels3d"]) else np.asarray(sample["labels3d"])
    return pts, feats.argmax(1), lab


def static_channels(pts: np.ndarray, lab: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(2, H, W): permanent and movable occupancy from all input points."""
    return np.stack([occupancy(pts[lab == Label.PERMANENT, :2], grid), occupancy(pts[lab == Label.MOVABLE, :2], grid)])


class StaticWorld:
    """t = 0 repeated: nothing moves."""

    name = "static"

    def __init__(self, grid: GridConfig = GridConfig(), sigma_cells: float = 0.5):
        # the same blur as ConstantVelocity at t = 0, so the two differ only in how people move
        self.grid, self.sigma = grid, sigma_cells

    def predict_one(self, sample: dict) -> np.ndarray:
        pts, frame, lab = _split(sample)
        now = frame == self.grid.n_input_frames - 1
        dyn = occupancy(pts[(lab == Label.DYNAMIC) & now, :2], self.grid)
        if self.sigma > 0:
            dyn = _blur(dyn, self.sigma)
        grids = np.concatenate([static_channels(pts, lab, self.grid), dyn[None]])
        return np.broadcast_to(grids[None], (self.grid.n_steps, *grids.shape))

    def __call__(self, samples: list[dict]) -> torch.Tensor:
        return torch.from_numpy(np.stack([self.predict_one(s) for s in samples]).astype(np.float32))


class TrackedVelocity(StaticWorld):
    """StaticWorld's dynamic cells shifted by their tracked velocity times t (blurred alike at every step).

    A grid with track_velocity carries the velocity grids in the sample (what the network reads, augmented
    alike); for any other grid they are built here from the sample's session (its tracks are cached on disk)."""

    name = "tracked_velocity"

    def __init__(self, grid: GridConfig = GridConfig(), sigma_cells: float = 0.5):
        super().__init__(grid, sigma_cells)
        self._sessions: dict[tuple, tuple] = {}  # (log, session, source) -> (build_tracks result, poses)

    def velocity(self, sample: dict) -> np.ndarray:
        """(2, H, W) tracked (vx, vy) per cell in the sample's sensor frame."""
        if self.grid.track_velocity:
            return np.asarray(sample["occupancy"][-2:], np.float64)
        meta = sample.get("meta")
        if not meta or "source" not in meta:
            raise ValueError("the tracked-velocity baseline needs the sample's session (meta with log, session, "
                             "frame and source) or a grid with track_velocity")
        key = (meta["log"], meta["session"], meta["source"])
        if key not in self._sessions:
            log = Log(meta["log"])
            self._sessions[key] = (session_tracks(log, meta["session"], meta["source"]),
                                   source_poses(log, meta["session"], meta["source"]))
        tracks, poses = self._sessions[key]
        xy, v = frame_tracks(tracks, meta["frame"])
        return sensor_velocity_grid(xy, v, poses[meta["frame"]], self.grid).astype(np.float64)

    def predict_one(self, sample: dict) -> np.ndarray:
        g = self.grid
        pts, frame, lab = _split(sample)
        xy = pts[(lab == Label.DYNAMIC) & (frame == g.n_input_frames - 1), :2].astype(np.float64)
        velocity = self.velocity(sample)
        half = g.size // 2
        c = np.clip(np.round(xy[:, 0] / g.dl).astype(np.int64) + half, 0, g.size - 1)
        r = np.clip(np.round(xy[:, 1] / g.dl).astype(np.int64) + half, 0, g.size - 1)
        v = velocity[:, r, c].T  # points outside the grid are cropped at every step anyway
        out = np.zeros((g.n_steps, 3, g.size, g.size), np.float32)
        out[:, :2] = static_channels(pts, lab, g)[None]
        for k in range(g.n_steps):
            out[k, 2] = _blur(occupancy(xy + k * g.dt * v, g), self.sigma)
        return out


def _blur(img: np.ndarray, sigma: float, mode: str = "mass") -> np.ndarray:
    """Gaussian blur of an occupancy image, clipped at 1, with sigma in cells.

    "mass": mass-preserving (with positions uncertain by sigma, a cell's probability of being occupied is the
    occupancy convolved with the position density); "peak": scaled so that an isolated occupied cell keeps 1
    at its centre (the blur only widens the footprint)."""
    if sigma <= 0:
        return img
    out = gaussian_filter(img, sigma, mode="constant", truncate=3.0)
    if mode == "peak":
        out = out / gaussian_filter(_delta(img.shape), sigma, mode="constant", truncate=3.0).max()
    return np.clip(out, 0, 1)


def _delta(shape: tuple[int, ...]) -> np.ndarray:
    d = np.zeros(shape, np.float32)
    d[shape[0] // 2, shape[1] // 2] = 1.0
    return d


@dataclass(frozen=True)
class KalmanConfig:
    """Constant-velocity Kalman filter on cluster centroids, and the DBSCAN / association settings."""

    eps: float = 0.5  # m, DBSCAN neighbourhood
    min_samples: int = 3
    gate: float = 0.8  # m, largest centroid jump accepted between consecutive frames
    meas_std: float = 0.05  # m, centroid noise
    accel_std: float = 0.5  # m/s^2, white-noise acceleration (walkers change speed slowly)
    init_speed_std: float = 2.0  # m/s, velocity prior of a new track (walking speeds reach ~2 m/s)
    base_sigma: float = 0.5  # cells, blur at t = 0
    max_speed: float = 2.5  # m/s; faster estimates (merged or split clusters) are scaled down to this
    blur: str = "mass"  # see _blur
    still_sigmas: float = 2.0  # speeds below this many posterior standard deviations are set to 0 (0: off)
    still_speed_std: float = 0.1  # m/s, velocity uncertainty of a track judged still (its process noise scales too)


def _kf_matrices(dt: float, cfg: KalmanConfig) -> tuple[np.ndarray, np.ndarray]:
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q = cfg.accel_std ** 2 * np.array([[dt ** 3 / 3, 0, dt ** 2 / 2, 0], [0, dt ** 3 / 3, 0, dt ** 2 / 2],
                                       [dt ** 2 / 2, 0, dt, 0], [0, dt ** 2 / 2, 0, dt]])
    return f, q


class ConstantVelocity:
    """DBSCAN clusters of dynamic points, tracked over the input frames by a Kalman filter and extrapolated."""

    name = "constant_velocity"

    def __init__(self, grid: GridConfig = GridConfig(), cfg: KalmanConfig = KalmanConfig()):
        self.grid, self.cfg = grid, cfg

    def clusters(self, xy: np.ndarray) -> list[np.ndarray]:
        """(M, 2) -> index arrays, one per DBSCAN cluster (noise points dropped)."""
        if len(xy) < self.cfg.min_samples:
            return []
        lab = DBSCAN(eps=self.cfg.eps, min_samples=self.cfg.min_samples).fit_predict(xy)
        return [np.flatnonzero(lab == k) for k in range(lab.max() + 1)]

    def tracks(self, pts: np.ndarray, frame: np.ndarray, lab: np.ndarray, times: list[float] | None = None
               ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Tracks alive in the current frame -> [(state (4,), covariance (4, 4), current points (M, 2))].
        times: the input frames' stamps (s, any origin), so the filter steps by the real spacing (a real
        lidar's stamps jitter); default: grid.dt apart."""
        cfg, n_frames = self.cfg, self.grid.n_input_frames
        times = np.arange(n_frames) * self.grid.dt if times is None else np.asarray(times, float)
        r = cfg.meas_std ** 2 * np.eye(2)
        hmat = np.eye(2, 4)
        states: list[np.ndarray] = []
        covs: list[np.ndarray] = []
        members: list[np.ndarray] = []
        seen: list[int] = []  # last frame each track was updated in
        for fi in range(n_frames):
            xy = pts[(lab == Label.DYNAMIC) & (frame == fi), :2]
            groups = self.clusters(xy)
            cents = np.array([xy[g].mean(0) for g in groups]).reshape(-1, 2)
            # predict every track one step
            f, q = _kf_matrices(times[fi] - times[fi - 1] if fi else self.grid.dt, cfg)
            for k in range(len(states)):
                states[k] = f @ states[k]
                covs[k] = f @ covs[k] @ f.T + q
            alive = [k for k in range(len(states)) if seen[k] == fi - 1]
            matched_c: set[int] = set()
            if alive and len(cents):
                pred = np.array([states[k][:2] for k in alive])
                cost = np.linalg.norm(pred[:, None] - cents[None], axis=2)
                rows, cols = linear_sum_assignment(cost)
                for a, ci in zip(rows, cols):
                    if cost[a, ci] > cfg.gate:
                        continue
                    k = alive[a]
                    s = hmat @ covs[k] @ hmat.T + r
                    gain = covs[k] @ hmat.T @ np.linalg.inv(s)
                    states[k] = states[k] + gain @ (cents[ci] - hmat @ states[k])
                    covs[k] = (np.eye(4) - gain @ hmat) @ covs[k]
                    members[k], seen[k] = xy[groups[ci]], fi
                    matched_c.add(ci)
            for ci in range(len(cents)):
                if ci not in matched_c:  # a new track, at rest with an uncertain velocity
                    states.append(np.array([*cents[ci], 0.0, 0.0]))
                    covs.append(np.diag([cfg.meas_std ** 2] * 2 + [cfg.init_speed_std ** 2] * 2))
                    members.append(xy[groups[ci]])
                    seen.append(fi)
        return [(states[k], covs[k], members[k]) for k in range(len(states)) if seen[k] == n_frames - 1]

    def predict_one(self, sample: dict) -> np.ndarray:
        g, cfg = self.grid, self.cfg
        pts, frame, lab = _split(sample)
        f, q = _kf_matrices(g.dt, cfg)
        out = np.zeros((g.n_steps, 3, g.size, g.size), np.float32)
        out[:, :2] = static_channels(pts, lab, g)[None]
        tracks = []  # (state, covariance, current points, still?)
        for state, cov, pts_k in self.tracks(pts, frame, lab, sample.get("meta", {}).get("input_times")):
            state, cov = state.copy(), cov.copy()
            speed = np.hypot(*state[2:])
            still = speed < cfg.still_sigmas * np.sqrt(0.5 * (cov[2, 2] + cov[3, 3]))
            if still:  # no significant motion: a standing person, whose velocity is known to be ~0
                state[2:] = 0.0
                cov[:2, 2:] = cov[2:, :2] = 0.0
                cov[2:, 2:] = np.eye(2) * cfg.still_speed_std ** 2
            elif speed > cfg.max_speed:
                state[2:] *= cfg.max_speed / speed
            tracks.append((state, cov, pts_k, still))
        # tracks with the same covariance (same update history, same motion model) are blurred together:
        # one blur per group and step
        groups: dict[tuple, list[int]] = {}
        for k, (_, cov, _, still) in enumerate(tracks):
            groups.setdefault((np.round(cov, 9).tobytes(), still), []).append(k)
        for (_, still), ks in groups.items():
            cov = tracks[ks[0]][1].copy()
            # a standing person keeps standing: its acceleration noise is scaled like its velocity uncertainty
            q_k = q * (cfg.still_speed_std / cfg.init_speed_std) ** 2 if still else q
            for step in range(g.n_steps):
                shifted = np.concatenate([tracks[k][2] + tracks[k][0][2:] * step * g.dt for k in ks])
                pos_var = 0.5 * (cov[0, 0] + cov[1, 1])  # m^2
                sigma = np.hypot(cfg.base_sigma, np.sqrt(pos_var) / g.dl)
                img = _blur(occupancy(shifted, g), sigma, cfg.blur)
                out[step, 2] = np.maximum(out[step, 2], img)
                cov = f @ cov @ f.T + q_k
        return out

    def __call__(self, samples: list[dict]) -> torch.Tensor:
        return torch.from_numpy(np.stack([self.predict_one(s) for s in samples]))


class FutureSOGM:
    """The SOGM built from labels of `source` for the sample's own frame: the annotation ceiling."""

    name = "annotation_ceiling"

    def __init__(self, grid: GridConfig = GridConfig(), source: str = "annotation"):
        self.grid, self.source = grid, source

    def __call__(self, samples: list[dict]) -> torch.Tensor:
        out = []
        for s in samples:
            m = s["meta"]
            try:
                sogm = load_sogm(m["log"], m["session"], m["frame"], self.source, self.grid)
            except SogmError:  # not cached yet
                build_sogm_labels(m["log"], m["session"], source=self.source, grid=self.grid, progress=False)
                sogm = load_sogm(m["log"], m["session"], m["frame"], self.source, self.grid)
            out.append(sogm)
        return torch.from_numpy(np.stack(out))
