"""Live costmaps: lidar sweeps and their poses in, one sweep at a time; nav2 costmaps in the levelled base frame
out. One code path behind `sogm run`'s costmaps (`replay_session`), examples/ros2_costmap_node.py (`LiveCostmaps`
fed from rclpy) and the node's latency measured offline (`replay_bag`: a bag's clouds and /tf, as the node
receives them).

    live = LiveCostmaps(Predictor.from_run(RUN), T_base_lidar=mount, frame_id="base_link")
    cm = live.push(frame, T_odom_lidar)     # a sogm.data.log.Frame in the lidar frame and its pose (4x4)
    cm                                      # Nav2Costmap, or None until the run's window of sweeps is complete
    live.last_latency                       # ms: network (merge + 3D + 2D + propagation), costmap, total, cpu

Each push keeps the sweep; a costmap needs the sweeps of the run's window (grid.window_steps: the sweeps 0.2 and
0.1 s before the newest for the `small` run), found by stamp as in training (sogm.labels.samples.window_frames).
The network's SOGM (calibrated where the run has a calibration) becomes risk and costmaps through
sogm.costmap.frames.costmap_in_base, which applies the mount. Thread-safe: a node may push from its subscriber
callback and predict in a worker thread (`add` then `costmap`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from sogm.core.errors import SogmError
from sogm.costmap.frames import costmap_in_base, session_mount
from sogm.costmap.nav2 import FRAME_ID, Nav2Costmap
from sogm.costmap.risk import RiskConfig
from sogm.data.log import Frame
from sogm.importers.bags import bag_kind, bag_source
from sogm.importers.fields import fields_to_frame
from sogm.inference.network_tracks import NetworkTracks
from sogm.labels.samples import window_frames


class LiveCostmaps:
    """A trained run's Predictor fed one sweep at a time (module docstring)."""

    def __init__(self, predictor, config: RiskConfig | None = None, T_base_lidar: np.ndarray | None = None,
                 frame_id: str = FRAME_ID):
        self.predictor, self.config = predictor, config or RiskConfig()
        self.grid = predictor.config.grid
        # a run that reads tracked velocities: the tracker follows what the network's own 3D head puts off the map
        self.tracks = NetworkTracks() if self.grid.track_velocity else None
        self.T_base_lidar = np.eye(4) if T_base_lidar is None else np.asarray(T_base_lidar, float)
        self.frame_id = frame_id
        self.span = (max(self.grid.window_steps) + 1) * self.grid.dt  # s of sweeps a window reaches back
        self._sweeps: list[tuple[Frame, np.ndarray]] = []
        self._lock = threading.Lock()
        self.last_latency: dict[str, float] = {}

    def add(self, frame: Frame, T_world_lidar: np.ndarray) -> bool:
        """Keep a sweep (False: not newer than the last one kept, dropped)."""
        with self._lock:
            if self._sweeps and frame.stamp <= self._sweeps[-1][0].stamp:
                return False
            self._sweeps.append((frame, np.asarray(T_world_lidar, float)))
            oldest = frame.stamp - self.span - self.grid.dt
            while self._sweeps[0][0].stamp < oldest:
                self._sweeps.pop(0)
            return True

    def window(self) -> tuple[list, np.ndarray] | None:
        """The newest sweep's window (frames, oldest first, None for a history sweep not there; poses (K, 4, 4)),
        or None while a merged input sweep is missing."""
        with self._lock:
            sweeps = list(self._sweeps)
        if not sweeps:
            return None
        stamps = np.array([f.stamp for f, _ in sweeps])
        try:
            w = window_frames(stamps, len(stamps) - 1, self.grid, "live sweeps")
        except SogmError:
            return None
        return [sweeps[j][0] if j >= 0 else None for j in w], np.stack([sweeps[max(j, 0)][1] for j in w])

    def costmap(self) -> Nav2Costmap | None:
        """The costmaps of the newest sweep, or None while its window is incomplete."""
        got = self.window()
        if got is None:
            return None
        frames, poses = got
        t0, c0 = time.perf_counter(), time.process_time()
        sogm = self.predictor.for_risk(self.predictor.predict_frames(frames, poses, tracker=self.tracks))
        t1 = time.perf_counter()
        cm = costmap_in_base(sogm, poses[-1], self.T_base_lidar, frames[-1].stamp, self.config, self.frame_id,
                             self.grid)
        t2, c2 = time.perf_counter(), time.process_time()
        self.last_latency = {"network": 1000 * (t1 - t0), "costmap": 1000 * (t2 - t1), "total": 1000 * (t2 - t0),
                             "cpu": 1000 * (c2 - c0),  # CPU time of the process, all its threads
                             **{f"network/{k}": v for k, v in self.predictor.last_latency.items()}}
        return cm

    def push(self, frame: Frame, T_world_lidar: np.ndarray, predict: bool = True) -> Nav2Costmap | None:
        """add, then (predict) the costmaps of this sweep."""
        if not self.add(frame, T_world_lidar) or not predict:
            return None
        return self.costmap()


@dataclass
class Latencies:
    """ms per costmap of a replay (the first, which includes one-off tracing, kept apart)."""

    total: list[float] = field(default_factory=list)
    network: list[float] = field(default_factory=list)
    costmap: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    def add(self, ms: dict) -> None:
        self.total.append(ms["total"])
        self.network.append(ms["network"])
        self.costmap.append(ms["costmap"])
        self.cpu.append(ms["cpu"])

    def summary(self) -> dict:
        def stats(v):
            v = np.asarray(v[1:] if len(v) > 1 else v, float)
            return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "min": float(v.min()),
                    "max": float(v.max())} if len(v) else {}
        return {"costmaps": len(self.total), "first_ms": self.total[0] if self.total else None,
                "total_ms": stats(self.total), "network_ms": stats(self.network), "costmap_ms": stats(self.costmap),
                "cpu_ms": stats(self.cpu),
                "note": "the first costmap (one-off tracing) is left out of the statistics"}


def replay_session(live: LiveCostmaps, session, poses: np.ndarray, every: int = 1,
                   latencies: Latencies | None = None) -> Iterator[tuple[int, Nav2Costmap]]:
    """Push every sweep of a log session (poses (N, 4, 4) T_world_lidar) through `live`, predicting at every
    `every`-th frame from the first -> (frame index, costmaps) for each frame whose window is complete."""
    if every < 1:
        raise SogmError(f"every must be >= 1, got {every}")
    if len(poses) != len(session):
        raise SogmError(f"{len(poses)} poses for {len(session)} frames", session.root)
    for i in range(len(session)):
        cm = live.push(session.read_frame(i), poses[i], predict=i % every == 0)
        if cm is not None:
            if latencies is not None:
                latencies.add(live.last_latency)
            yield i, cm


def session_live(predictor, session, config: RiskConfig | None = None) -> LiveCostmaps:
    """A LiveCostmaps with the session's mount and base frame (meta.json; identity and base_link without)."""
    mount, frame_id = session_mount(session.meta)
    return LiveCostmaps(predictor, config, mount, frame_id)


def replay_bag(bag: str | Path, predictor, topic: str | None = None, every: int = 1, odometry: str = "auto",
               base_frame: str = "base_link", config: RiskConfig | None = None,
               latencies: Latencies | None = None, max_sweeps: int | None = None) -> Iterator[tuple[int, Nav2Costmap]]:
    """A bag's clouds through LiveCostmaps as the ROS 2 node gets them: each cloud decoded from its message, posed
    by the bag's odometry at its stamp (/tf or /odom: T_odom_base(t) @ T_base_lidar from /tf_static) ->
    (sweep index, costmaps)."""
    bag = Path(bag)
    kind = bag_kind(bag)
    if kind is None:
        raise SogmError("not a bag (.bag, .mcap, or a ROS 2 bag folder)", bag)
    source = bag_source(bag, kind, topic, base_frame)
    name = next((k for k in ("tf", "odom") if k in source.odometry), None) if odometry == "auto" else odometry
    if name not in source.odometry:
        raise SogmError(f"the bag has no {odometry} odometry of {base_frame} with the lidar's mount in /tf_static "
                        "(the node needs both)", bag)
    poses = source.odometry[name]
    mount, frame_id = session_mount(source.meta)
    live = LiveCostmaps(predictor, config, mount, frame_id)
    for k, raw in enumerate(source.frames()):
        if max_sweeps is not None and k >= max_sweeps:
            break
        frame = fields_to_frame(raw.load(), raw.stamp, raw.where).frame
        if frame is None:
            continue
        cm = live.push(frame, poses.for_frames(np.array([raw.stamp]))[0], predict=k % every == 0)
        if cm is not None:
            if latencies is not None:
                latencies.add(live.last_latency)
            yield k, cm
