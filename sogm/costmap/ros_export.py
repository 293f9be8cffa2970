"""Outputs that ROS tools load: the permanent map as a nav2 map (map.yaml + map.pgm) and the costmaps as
nav_msgs/msg/OccupancyGrid messages in an MCAP bag.

nav2 map (`write_nav2_map`; map_server's format, mode trinary): the annotation's permanent map
(LOG/annotation/map/map.npz) projected to 2D in the blocking height band, PerceptionConfig.z_min to z_max (0.15
to 1.9 m) above the annotation's ground model, the band the tracker reads as obstacles. Pixels: 0 occupied
(a permanent voxel in the band), 254 free (the floor was seen there: ground-labelled points of the annotated
sessions, and the cells their beams crossed from the lidar: 2D ray casting, so the robot's blind circle is
free too), 205 unknown. `origin` is [x, y, yaw] of the lower-left pixel's outer corner in
the annotation's world frame (the image's first row is the top, +y), `negate: 0`, `occupied_thresh: 0.65`,
`free_thresh: 0.1`: 205 reads (255 - 205) / 255 = 0.196 and is unknown under either comparison map_server
implementations make (> occupied, < free), where 0.196 itself would sit on the edge.

OccupancyGrid MCAP (`write_costmap_mcap`, rosbags' writer, a ROS 2 bag folder with MCAP storage): one topic per
layer, `/sogm/static` and `/sogm/dynamic/t<h>s` (h = 0, 1, 2, 3, 4 by default; '.' written as '_': ROS name
tokens may not start with a digit nor hold a '.'), every message with header.frame_id the costmaps' frame
(`base_link`, levelled: sogm.costmap.frames) and header.stamp the sweep's stamp, since the grid is fixed to the
robot at that sweep; `info.map_load_time` is the instant the layer forecasts (stamp + h). `/sogm/robot_pose`
(geometry_msgs/msg/PoseStamped in the world frame) places each costmap in the world. Values follow nav2's
costmap_2d publisher (`occupancy_values`): 0 -> 0, 1..252 -> 1 + (97 (v - 1)) // 251 (so 252 -> 98),
253 INSCRIBED -> 99, 254 LETHAL -> 100, 255 NO_INFORMATION -> -1.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy.ndimage import binary_closing

from sogm.annotate.ground import GroundModel
from sogm.annotate.pipeline import load_map
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import write_bytes, write_text
from sogm.costmap.nav2 import Nav2Costmap
from sogm.data.annotation import annotation_labels, annotation_poses, is_annotated, map_dir
from sogm.data.log import Log
from sogm.tracking.perception import PerceptionConfig

OCCUPIED_PIXEL, FREE_PIXEL, UNKNOWN_PIXEL = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.1
HORIZONS = (0.0, 1.0, 2.0, 3.0, 4.0)
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def occupancy_values(cost: np.ndarray) -> np.ndarray:
    """nav2 uint8 costs -> OccupancyGrid int8 values, as nav2_costmap_2d's publisher translates them."""
    table = np.empty(256, np.int8)
    table[0] = 0
    table[1:253] = 1 + (97 * (np.arange(1, 253) - 1)) // 251
    table[253], table[254], table[255] = 99, 100, -1
    return table[np.asarray(cost, np.uint8)]


# ---- the nav2 map ---------------------------------------------------------------------------------------------
@dataclass
class Map2D:
    """A 2D map: pixels (H, W) uint8 (0 occupied, 254 free, 205 unknown), row 0 at the lowest y (flip to write the
    image); origin (x, y) of cell (0, 0)'s outer corner in the annotation's world frame; resolution m/cell."""

    pixels: np.ndarray
    origin: np.ndarray
    resolution: float

    def image(self) -> np.ndarray:
        return np.ascontiguousarray(self.pixels[::-1])  # the first image row is the top (highest y)


def _ground_rays(log: Log, max_frames: int, max_rays: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """World x, y of the ground-labelled points of a few evenly spaced frames of every annotated session, and of
    the lidar at each point's sweep (so many rays a frame at most, evenly drawn)."""
    hits, origins = [np.zeros((0, 2))], [np.zeros((0, 2))]
    for sid in log.session_ids():
        if not is_annotated(log, sid):
            continue
        session, poses = log.session(sid), annotation_poses(log, sid)
        for i in np.unique(np.linspace(0, len(session) - 1, min(len(session), max_frames)).round().astype(int)):
            ground = np.flatnonzero(annotation_labels(log, sid, int(i), session) == Label.GROUND)
            ground = ground[:: max(1, len(ground) // max_rays)]
            p = session.read_frame(int(i)).points[ground].astype(np.float64)
            hits.append(p @ poses[i, :2, :3].T + poses[i, :2, 3])
            origins.append(np.repeat(poses[i, None, :2, 3], len(p), axis=0))
    return np.concatenate(hits), np.concatenate(origins)


def _ray_cells(hits: np.ndarray, origins: np.ndarray, step: float, chunk: int = 20000) -> np.ndarray:
    """x, y samples every `step` along each ray from its origin to its ground hit: space the beam crossed above
    the floor, the robot's blind circle included."""
    out = [np.zeros((0, 2))]
    for k in range(0, len(hits), chunk):
        h, o = hits[k:k + chunk], origins[k:k + chunk]
        n = np.maximum(1, np.ceil(np.linalg.norm(h - o, axis=1) / step).astype(np.int64))
        ray = np.repeat(np.arange(len(h)), n)
        t = (np.arange(len(ray)) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
        out.append(o[ray] + t[:, None] * (h[ray] - o[ray]))
    return np.concatenate(out)


def _cells(xy: np.ndarray, origin: np.ndarray, shape: tuple[int, int], resolution: float) -> np.ndarray:
    mask = np.zeros(shape, bool)
    ij = np.floor((xy - origin) / resolution).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
    mask[ij[ok, 1], ij[ok, 0]] = True
    return mask


def permanent_map_2d(log: Log | str | Path, resolution: float = 0.1, perception: PerceptionConfig | None = None,
                     margin: float = 1.0, max_frames: int = 40) -> Map2D:
    """The annotation's permanent map in the blocking height band, with the floor seen as free (module doc)."""
    log = log if isinstance(log, Log) else Log(log)
    if not (map_dir(log) / "map.npz").is_file():
        raise SogmError("the log has no permanent map (run `sogm annotate`)", map_dir(log))
    perception = perception or PerceptionConfig()
    arrays = load_map(log)
    pts = np.asarray(arrays["permanent_points"], np.float64).reshape(-1, 3)
    height = pts[:, 2] - GroundModel.from_arrays(arrays).height_at(pts[:, :2])
    blocking = pts[(height > perception.z_min) & (height < perception.z_max), :2]
    floor, origins = _ground_rays(log, max_frames)
    xy = np.concatenate([blocking, floor])
    if not len(xy):
        raise SogmError("the permanent map and the annotation's ground are empty", map_dir(log))
    origin = np.floor((xy.min(0) - margin) / resolution) * resolution
    w, h = (np.ceil((xy.max(0) + margin - origin) / resolution).astype(int) + 1)
    occupied = _cells(blocking, origin, (h, w), resolution)
    seen = _cells(np.concatenate([floor, _ray_cells(floor, origins, resolution / 2)]), origin, (h, w), resolution)
    free = binary_closing(seen, np.ones((3, 3), bool)) & ~occupied
    pixels = np.full((h, w), UNKNOWN_PIXEL, np.uint8)
    pixels[free], pixels[occupied] = FREE_PIXEL, OCCUPIED_PIXEL
    return Map2D(pixels, origin, float(resolution))


def write_pgm(path: str | Path, image: np.ndarray) -> None:
    """Binary greyscale PGM (P5, maxval 255)."""
    image = np.ascontiguousarray(image, np.uint8)
    h, w = image.shape
    write_bytes(path, f"P5\n{w} {h}\n255\n".encode() + image.tobytes())


def write_nav2_map(folder: str | Path, m: Map2D, name: str = "map") -> Path:
    """folder/<name>.pgm and folder/<name>.yaml (map_server's format); returns the yaml's path."""
    folder = Path(folder)
    write_pgm(folder / f"{name}.pgm", m.image())
    yaml = (f"image: {name}.pgm\n"
            "mode: trinary\n"
            f"resolution: {m.resolution:.6f}\n"
            f"origin: [{m.origin[0]:.6f}, {m.origin[1]:.6f}, 0.0]\n"
            "negate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH}\n"
            f"free_thresh: {FREE_THRESH}  # unknown pixels (205) read 0.196: between the thresholds\n")
    write_text(folder / f"{name}.yaml", yaml)
    return folder / f"{name}.yaml"


# ---- OccupancyGrid messages -----------------------------------------------------------------------------------
def layer_topic(horizon: float) -> str:
    return "/sogm/dynamic/t" + f"{horizon:g}".replace(".", "_") + "s"


def costmap_layers(cm: Nav2Costmap, horizons: Iterable[float] = HORIZONS) -> list[tuple[str, float, np.ndarray]]:
    """[(topic, horizon s, uint8 (H, W) layer)]: the static layer, then the dynamic layer at each horizon that the
    costmap holds."""
    out = [("/sogm/static", 0.0, cm.static_cost)]
    for h in horizons:
        k = int(round(h / cm.dt))
        if 0 <= k < len(cm.dynamic_cost):
            out.append((layer_topic(h), k * cm.dt, cm.dynamic_cost[k]))
    return out


def grid_fields(cm: Nav2Costmap, layer: np.ndarray, horizon: float = 0.0) -> dict:
    """What a nav_msgs/msg/OccupancyGrid of one layer holds, as plain values (for rosbags' and rclpy's message
    classes alike): frame_id, stamp, load_time (s), resolution, width, height, origin (x, y, z), orientation
    (x, y, z, w), data (int8, row-major from the origin, +x fastest)."""
    yaw = float(cm.origin[2])
    return {"frame_id": cm.frame_id, "stamp": float(cm.stamp), "load_time": float(cm.stamp) + float(horizon),
            "resolution": float(cm.resolution), "width": int(layer.shape[1]), "height": int(layer.shape[0]),
            "origin": (float(cm.origin[0]), float(cm.origin[1]), 0.0),
            "orientation": (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))),
            "data": np.ascontiguousarray(occupancy_values(layer)).reshape(-1)}


class _Messages:
    """rosbags message builders for the costmap MCAP."""

    def __init__(self, store):
        self.T = store.types

    def time(self, t: float):
        sec = int(np.floor(t))
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=min(int(round((t - sec) * 1e9)), 999_999_999))

    def header(self, t: float, frame: str):
        return self.T["std_msgs/msg/Header"](stamp=self.time(t), frame_id=frame)

    def pose(self, xyz, quat):
        T = self.T
        return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](
                                               x=quat[0], y=quat[1], z=quat[2], w=quat[3]))

    def grid(self, f: dict):
        info = self.T["nav_msgs/msg/MapMetaData"](map_load_time=self.time(f["load_time"]), resolution=f["resolution"],
                                                  width=f["width"], height=f["height"],
                                                  origin=self.pose(f["origin"], f["orientation"]))
        return self.T[OCCUPANCY_GRID](header=self.header(f["stamp"], f["frame_id"]), info=info, data=f["data"])

    def robot_pose(self, cm: Nav2Costmap, world_frame: str):
        x, y, yaw = (float(v) for v in cm.robot_pose)
        return self.T[POSE_STAMPED](header=self.header(cm.stamp, world_frame),
                                    pose=self.pose((x, y, 0.0), (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))))


def write_costmap_mcap(path: str | Path, costmaps: Iterable[Nav2Costmap], horizons: Iterable[float] = HORIZONS,
                       world_frame: str = "map") -> dict[str, int]:
    """A ROS 2 bag folder (MCAP storage) at `path` with the costmaps' layers as OccupancyGrid messages (module
    doc); an existing bag there is replaced. Returns the message count per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    store = get_typestore(Stores.LATEST)
    build, conns, counts = _Messages(store), {}, {}
    horizons = tuple(horizons)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for cm in costmaps:
            t_ns = int(round(cm.stamp * 1e9))
            items = [(topic, OCCUPANCY_GRID, build.grid(grid_fields(cm, layer, h)))
                     for topic, h, layer in costmap_layers(cm, horizons)]
            items.append(("/sogm/robot_pose", POSE_STAMPED, build.robot_pose(cm, world_frame)))
            for topic, msgtype, msg in items:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(conns[topic], t_ns, store.serialize_cdr(msg, msgtype))
                counts[topic] = counts.get(topic, 0) + 1
    return counts
