"""The ways the navigating robot fills its SOGM (41, 3, H, W) at each replan.

All share the static channels: the robot's static map of the session cropped to the local grid (permanent
channel). They differ in the dynamic channel, built from what the robot perceives (points not in the map):
    NoPreds   current frame only: today's occupancy repeated at every future step
    LinSOGM   clusters of new points tracked over sweeps; moving ones shifted at constant velocity (with the
              tracks the last sweep missed, from their last cluster)
    DeepSOGM  the trained network (sogm.inference.predict.Predictor) on the last 3 frames (and the perceiver's tracks,
              for a run with grid.track_velocity); only its dynamic channel
              is used, so that static risk is the same for every predictor. At t = 0 the perceived points are
              occupied whatever the network says (observed_present)
    DeepLinSOGM  DeepSOGM and LinSOGM together: in each cell and step the larger of the two
    DeepFlowSOGM the network alone without its occupancy forecast: the perceived points moved on at the network's
              own t = 0 motion field (its flow head), as LinSOGM moves them at their tracks' velocities
    GtSOGM    the true future of the simulated people (an oracle; the only one that reads simulator state)
    GtLinSOGM every simulated person (occluded ones too) moved at their true present velocity: an oracle of
              perception but not of intent, the best a constant-velocity forecast could do (a reference)
    GtBlindSOGM the true future of the crowd with the robot taken out of it: an oracle of where people mean to go,
              but not of how they will make way for the robot (a reference)
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.costmap.nav2 import disc_footprint
from sogm.inference.predict import Predictor
from sogm.tracking.perception import (
    PerceptionConfig,
    StaticMap,
    Tracker,
    cell_centres_world,
    new_points,
    obstacle_points,
    robot_xy_to_cells,
    track_clusters,
    world_to_robot,
    yaw_rotation,
)

PREDICTORS = ("nopreds", "linsogm", "deepsogm", "deeplinsogm", "deepflowsogm", "gtsogm", "gtlinsogm", "gtblindsogm")
NETWORK_PREDICTORS = ("deepsogm", "deeplinsogm", "deepflowsogm")  # those that need a trained run


@dataclass
class Observation:
    """What the robot has at a replan: its pose (x, y, yaw) now, and the sweeps its predictor reads (sogm Frames
    in the sensor frame, one per step of the predictor's frame_steps, oldest first; None where that sweep was
    before the episode began) with their T_world_sensor (4, 4) (None likewise), `dt` s a step."""

    stamp: float
    pose: np.ndarray
    sensor_poses: list
    dt: float
    raw_frames: list | None = None


class Perceiver:
    """Per-sweep perception shared by the perception-based predictors: new points, clusters, tracks.

    Each track keeps the points of its last cluster, so that a person missed by one or two sweeps (occluded by
    someone passing, or too few returns) is still drawn, moved on, until the tracker drops them (max_unseen)."""

    def __init__(self, static_map: StaticMap, cfg: PerceptionConfig | None = None):
        self.map = static_map
        self.cfg = cfg or PerceptionConfig()
        self.tracker = Tracker(self.cfg)
        self.last_new = np.zeros((0, 2))
        self.last_labels = np.zeros(0, int)
        self.last_tracks = np.zeros(0, int)
        self.shapes: dict[int, np.ndarray] = {}  # track id -> its last cluster's points about its centroid

    def update(self, points_sensor: np.ndarray, T_world_sensor: np.ndarray, dt: float) -> None:
        xy = obstacle_points(points_sensor, T_world_sensor, self.cfg)
        self.last_new = new_points(xy, self.map, self.cfg)
        self.last_labels, centroids, self.last_tracks = track_clusters(self.last_new, self.tracker, dt)
        tracks = self.tracker.tracks
        shapes = {t.id: self.shapes[t.id] for t in tracks if t.id in self.shapes}
        for k, ti in enumerate(self.last_tracks):
            shapes[tracks[ti].id] = self.last_new[self.last_labels == k] - centroids[k]
        self.shapes = shapes

    def point_velocities(self) -> np.ndarray:
        """(N, 2) world velocity of every new point of the last sweep (its track's, 0 if not moving)."""
        v = self.tracker.velocities(self.last_tracks)
        return v[self.last_labels] if len(self.last_labels) else np.zeros((0, 2))

    def coasted(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 2) world points and (M, 2) velocities of the live tracks the last sweep missed: their last
        cluster, moved on to now."""
        tracker = self.tracker
        missed = np.setdiff1d(np.arange(len(tracker.tracks)), self.last_tracks)
        if not len(missed):
            return np.zeros((0, 2)), np.zeros((0, 2))
        v = tracker.velocities(missed)
        pts, vel = [], []
        for ti, vi in zip(missed, v):
            t = tracker.tracks[ti]
            pts.append(t.position + vi * (tracker.time - t.last_seen) + self.shapes[t.id])
            vel.append(np.broadcast_to(vi, pts[-1].shape))
        return np.concatenate(pts), np.concatenate(vel)


def _rasterise(xy_robot: np.ndarray, layer_of_point: np.ndarray, n_layers: int, grid: GridConfig,
               dilate: int) -> np.ndarray:
    """(n_layers, H, W) float32 {0, 1}: cells hit by points (robot frame) in their layer, grown by a disc of
    `dilate` cells (a lidar sees only the near side of a person)."""
    h = grid.size
    out = np.zeros((n_layers, h, h), np.float32)
    r, c, _ = robot_xy_to_cells(xy_robot, grid)
    near = (r >= -dilate) & (r < h + dilate) & (c >= -dilate) & (c < h + dilate)
    p = h + 2 * dilate  # unique hit cells first (many points share a cell), then grow them
    cells = np.unique((layer_of_point[near] * p + r[near] + dilate) * p + c[near] + dilate)
    ll, rest = np.divmod(cells, p * p)
    r, c = np.divmod(rest, p)
    offsets = np.argwhere(disc_footprint(dilate * grid.dl, grid.dl)) - dilate  # (K, 2)
    rr = (r[:, None] - dilate + offsets[None, :, 0]).ravel()
    cc = (c[:, None] - dilate + offsets[None, :, 1]).ravel()
    ll = np.repeat(ll, len(offsets))
    ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < h)
    out[ll[ok], rr[ok], cc[ok]] = 1.0
    return out


def _moved_on(xy: np.ndarray, vel: np.ndarray, pose: np.ndarray, grid: GridConfig, dilate: int) -> np.ndarray:
    """(T, H, W): world points (N, 2) moved on at their world velocities (N, 2), step by step, in pose's frame."""
    t = np.arange(grid.n_steps) * grid.dt
    moved = (xy[None] + t[:, None, None] * vel[None]).reshape(-1, 2)  # (T * N, 2)
    layer = np.repeat(np.arange(grid.n_steps), len(xy))
    return _rasterise(world_to_robot(moved, pose), layer, grid.n_steps, grid, dilate)


class SogmBuilder(ABC):
    """Common frame of every predictor: the static channel and the layer/time bookkeeping."""

    name = "base"
    frame_steps = (0,)  # sim steps before each replan of the sweeps it reads (the navigator renders and keeps them)

    def __init__(self, static_map: StaticMap, grid: GridConfig | None = None, body_dilation: int = 1):
        self.map = static_map
        self.grid = grid or GridConfig()
        self.body_dilation = body_dilation

    def empty(self, pose: np.ndarray) -> np.ndarray:
        g = self.grid
        s = np.zeros((g.n_steps, 3, g.size, g.size), np.float32)
        s[:, 0] = self.map.local(pose, g)[None]
        return s

    def perceived_now(self, obs: Observation, perceiver: Perceiver) -> np.ndarray:
        """(H, W): 1 where the last sweep has points that are not in the map (dilated by the body)."""
        xy = world_to_robot(perceiver.last_new, obs.pose)
        return _rasterise(xy, np.zeros(len(xy), int), 1, self.grid, self.body_dilation)[0]

    @abstractmethod
    def predict(self, obs: Observation, perceiver: Perceiver) -> np.ndarray:
        """The (41, 3, H, W) SOGM this predictor believes, in the robot frame of `obs`."""


class NoPreds(SogmBuilder):
    name = "nopreds"

    def predict(self, obs, perceiver):
        s = self.empty(obs.pose)
        s[:, 2] = self.perceived_now(obs, perceiver)[None]
        return s


class LinSOGM(NoPreds):
    name = "linsogm"

    def predict(self, obs, perceiver):
        s = self.empty(obs.pose)
        s[:, 2] = self.moved_at_constant_velocity(obs, perceiver)
        return s

    def moved_at_constant_velocity(self, obs, perceiver) -> np.ndarray:
        """(T, H, W) dynamic layer: the perceived points moved by their tracks' velocities, step by step."""
        g = self.grid
        p, v = perceiver.last_new, perceiver.point_velocities()
        if perceiver.cfg.coast:
            cp, cv = perceiver.coasted()
            p, v = np.concatenate([p, cp]), np.concatenate([v, cv])
        return _moved_on(p, v, obs.pose, g, self.body_dilation)


class GtSOGM(SogmBuilder):
    """future(horizon_steps, dt) -> (T, A, 2) world xy and (A,) radii of the people: the simulator's truth."""

    name = "gtsogm"

    def __init__(self, static_map, future, grid=None, body_dilation: int = 1):
        super().__init__(static_map, grid, body_dilation)
        self.future = future

    def predict(self, obs, perceiver):
        g = self.grid
        s = self.empty(obs.pose)
        xy, radius = self.future(g.n_steps, g.dt)  # (T, A, 2), (A,)
        if xy.size == 0:
            return s
        h, dl = g.size, g.dl
        reach = radius + 0.5 * dl  # a cell is occupied when its centre is this close to the person's
        n = int(np.ceil(reach.max() / dl))
        # per step and person, only the (2n+1)^2 cells around them: the robot-frame grid is axis-aligned
        p = world_to_robot(xy.reshape(-1, 2), obs.pose).reshape(xy.shape)  # (T, A, 2)
        off = np.arange(-n, n + 1)
        cols = np.rint(p[..., 0] / dl).astype(int)[..., None, None] + off[None, None, None, :]  # (T, A, 1, 2n+1)
        rows = np.rint(p[..., 1] / dl).astype(int)[..., None, None] + off[None, None, :, None]  # (T, A, 2n+1, 1)
        d = np.hypot(cols * dl - p[..., 0, None, None], rows * dl - p[..., 1, None, None])
        rows, cols = rows + h // 2, cols + h // 2
        hit = (d <= reach[None, :, None, None]) & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < h)
        k = np.broadcast_to(np.arange(len(xy))[:, None, None, None], hit.shape)
        s[k[hit], 2, np.broadcast_to(rows, hit.shape)[hit], np.broadcast_to(cols, hit.shape)[hit]] = 1.0
        return s


def fit_grid(sogm: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(T, 3, h, w) -> (grid.n_steps, 3, H, H): centre-crop or zero-pad in space (same cell size assumed),
    repeat the last step or cut in time, so a network trained on another grid size still plugs in."""
    if sogm.ndim != 4 or sogm.shape[1] != 3:
        raise SogmError(f"predictor returned shape {sogm.shape}, expected (T, 3, H, W)")
    t = np.minimum(np.arange(grid.n_steps), len(sogm) - 1)
    sogm = sogm[t]
    h = grid.size
    out = np.zeros((grid.n_steps, 3, h, h), np.float32)
    sh, sw = sogm.shape[2:]
    # centre cell sh // 2 of the source lands on centre cell h // 2 of the target
    r0, c0 = h // 2 - sh // 2, h // 2 - sw // 2
    rs, cs = max(0, -r0), max(0, -c0)
    rd, cd = max(0, r0), max(0, c0)
    nr, nc = min(sh - rs, h - rd), min(sw - cs, h - cd)
    out[:, :, rd:rd + nr, cd:cd + nc] = sogm[:, :, rs:rs + nr, cs:cs + nc]
    return out


def carried_forward(dynamic: np.ndarray, pose_then: np.ndarray, pose_now: np.ndarray, steps: int,
                    grid: GridConfig) -> np.ndarray:
    """A (T, H, W) forecast made `steps` forecast steps ago in the robot frame of pose_then -> the same forecast
    from now on, in the robot frame of pose_now: layer i is the old layer i + steps (the last one held beyond the
    horizon), resampled at the nearest old cell; cells the old grid did not cover are 0."""
    t = len(dynamic)
    then = world_to_robot(cell_centres_world(pose_now, grid).reshape(-1, 2), pose_then)
    r, c, inside = robot_xy_to_cells(then, grid)
    out = np.zeros((t, grid.size * grid.size), dynamic.dtype)
    layers = np.minimum(np.arange(t) + steps, t - 1)
    out[:, inside] = dynamic[layers][:, r[inside], c[inside]]
    return out.reshape(t, grid.size, grid.size)


@lru_cache(maxsize=2)
def _loaded(predictor_class, run: str, device: str | None):
    """One Predictor per run and device in a process: the episodes of `sogm nav` share its weights and traces."""
    return predictor_class.from_run(run) if device is None else predictor_class.from_run(run, device=device)


class DeepSOGM(SogmBuilder):
    """The trained network on the sweeps it was trained on (its grid's window_steps); its dynamic channel beside
    the map's static one.

    observed_present: the t = 0 layer is also 1 wherever the last sweep has points off the map, as for NoPreds.
    The present is measured, not predicted: where the network's segmentation misses a person next to the robot
    (its t = 0 AP is ~0.8), the risk maps, which diffuse t = 0 over the first second, would otherwise let the
    planner drive into someone the lidar sees.

    network_latency: None, the network runs in the replan (the planner waits for it). A number of seconds: the
    network runs beside the planner (a GPU, or a core of its own) on each replan's sweeps, and its forecast
    reaches the planner that long after the sweep it read. Each replan then reads the newest forecast that old,
    carried forward to its own time and pose, while the parts measured now (the perceived present, and
    DeepLinSOGM's tracks) are from the newest sweep. network_s: the network's wall time so far."""

    name = "deepsogm"

    def __init__(self, static_map, run, grid=None, body_dilation: int = 1, device: str | None = None,
                 observed_present: bool = True, network_latency: float | None = None):
        super().__init__(static_map, grid, body_dilation)
        self.observed_present = observed_present
        self.network_latency = network_latency
        self.forecasts = []  # with network_latency: (stamp, pose, dynamic layer) of those not yet superseded
        self.network_s = 0.0
        self.predictor = _loaded(Predictor, str(Path(run).resolve()), device)
        self.frame_steps = self.predictor.config.grid.window_steps  # the run's window, not the navigator's
        self.n_input = self.predictor.config.grid.n_input_frames
        self.reads_tracks = self.predictor.config.grid.track_velocity

    def network_forecast(self, obs, perceiver) -> np.ndarray | None:
        """(T, H, W) the network's dynamic channel on the sweeps of `obs`, on the risk maps' scale; None before
        the sweeps it reads exist (the first replans)."""
        frames = obs.raw_frames
        if frames is None or any(f is None for f in frames[-self.n_input:]):
            return None
        t0 = time.perf_counter()
        # a history sweep from before the episode is None (an empty grid, as in a session's first seconds)
        poses = np.stack([np.eye(4) if T is None else T for T in obs.sensor_poses])
        # a run with grid.track_velocity reads the perceiver's tracks, as training read the same tracker's
        tracks = (perceiver.last_new, perceiver.point_velocities()) if self.reads_tracks else None
        sogm = fit_grid(self.predictor.for_risk(self.predictor.predict_frames(frames, poses, tracks)), self.grid)
        self.network_s += time.perf_counter() - t0
        return sogm[:, 2]

    def ready(self, obs, output) -> tuple | None:
        """Queue this replan's network output (None: there is none) and return (stamp, pose, output) of the
        newest one that has reached the planner: at once without network_latency, else that long after its sweep
        (None while there is none)."""
        if output is not None:
            self.forecasts.append((obs.stamp, obs.pose.copy(), output))
        wait = 0.0 if self.network_latency is None else self.network_latency
        ready = [k for k, f in enumerate(self.forecasts) if f[0] <= obs.stamp - wait + 1e-9]
        if not ready:
            return None
        newest = self.forecasts[ready[-1]]
        del self.forecasts[:ready[-1]]  # the older ones are superseded
        return newest

    def newest_ready(self, obs, forecast: np.ndarray | None) -> np.ndarray | None:
        """With network_latency: the newest forecast that has reached the planner, carried forward to now."""
        if (newest := self.ready(obs, forecast)) is None:
            return None
        stamp, pose, dynamic = newest
        return carried_forward(dynamic, pose, obs.pose, int(round((obs.stamp - stamp) / self.grid.dt)), self.grid)

    def predict(self, obs, perceiver):
        dynamic = self.network_forecast(obs, perceiver)
        if self.network_latency is not None:
            dynamic = self.newest_ready(obs, dynamic)
        if dynamic is None:
            return NoPreds.predict(self, obs, perceiver)  # the first replans, before a forecast exists
        s = self.empty(obs.pose)
        # only the dynamic channel: the static channels stay the map's, so the static risk (charged per metre
        # locally and in the global cost-to-go alike) is the same for every predictor
        s[:, 2] = dynamic
        if self.observed_present:
            s[0, 2] = np.maximum(s[0, 2], self.perceived_now(obs, perceiver))
        return s


class DeepLinSOGM(DeepSOGM):
    """The network's forecast and the constant-velocity tracker's together (the larger of the two per cell and
    step). Why: the tracker keeps each perceived person a sharp, fully occupied disc on a straight line, which
    the planner cannot cut through, while the network's probability near a person thins out with the horizon
    (issue 6's traced contacts); the network adds where people turn, slow down or stop."""

    name = "deeplinsogm"

    def predict(self, obs, perceiver):
        s = super().predict(obs, perceiver)
        s[:, 2] = np.maximum(s[:, 2], LinSOGM.moved_at_constant_velocity(self, obs, perceiver))
        return s


class DeepFlowSOGM(DeepSOGM):
    """The network's own motion field (net2d.advect runs: its t = 0 flow head) in place of the tracker: every
    point of the last sweep off the map moved on at the network's flow where it lies, as LinSOGM moves it at its
    track's velocity, and like it only where that is faster than PerceptionConfig.moving_speed. No tracker is
    read; the network's occupancy forecast is not used."""

    name = "deepflowsogm"

    def __init__(self, static_map, run, **kwargs):
        super().__init__(static_map, run, **kwargs)
        if self.predictor.model.flow_head is None:
            raise SogmError("deepflowsogm needs a run trained with net2d.advect (a flow head)", run)

    def network_flow(self, obs, perceiver) -> np.ndarray | None:
        """(2, h, w) the network's t = 0 velocity (m/s, x then y) on its own grid in the robot frame of obs."""
        if self.network_forecast(obs, perceiver) is None:
            return None
        g = self.predictor.config.grid
        return self.predictor.last_flow[0].float().cpu().numpy() * (g.dl / g.dt)

    def predict(self, obs, perceiver):
        if (newest := self.ready(obs, self.network_flow(obs, perceiver))) is None:
            return NoPreds.predict(self, obs, perceiver)
        _, pose, flow = newest  # the flow of the sweep it read: sampled where the points are now, in its frame
        rows, cols, inside = robot_xy_to_cells(world_to_robot(perceiver.last_new, pose), self.predictor.config.grid)
        v = np.zeros_like(perceiver.last_new)
        v[inside] = flow[:, rows[inside], cols[inside]].T
        v[np.hypot(v[:, 0], v[:, 1]) < perceiver.cfg.moving_speed] = 0.0  # as LinSOGM moves only moving tracks
        s = self.empty(obs.pose)
        s[:, 2] = _moved_on(perceiver.last_new, v @ yaw_rotation(pose[2]).T, obs.pose, self.grid, self.body_dilation)
        return s
