"""Coordinate frames of a ROS recording: the lidar's mount on the robot (/tf_static) and the robot's odometry
(/tf, or nav_msgs/Odometry on /odom), read from the bag's transforms without a ROS install.

    T_a_b         4x4 float64: the pose of frame b in frame a (a point in b's coordinates, p_a = T_a_b @ p_b)
    T_base_lidar  the mount: the lidar frame (the PointCloud2 header's frame_id) in the robot's base frame
                  (`base_link` by default), from the static transforms only
    T_odom_base   the odometry: the base frame in the root of its tree of transforms (`odom`, or `map` where a
                  localisation publishes map -> odom), interpolated at any stamp (linear, slerp)

`FrameTree` holds the transforms of one recording; `TransformPoses` hands the session's lidar poses
T_odom_lidar = T_odom_base(t) @ T_base_lidar out to the importer in place of a pose file (`--poses`), so that the
log keeps points in the lidar frame and its poses.txt is T_world_sensor as everywhere else.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sogm.core.errors import SogmError

# A stamp may lie this far outside the span of a transform's messages and take the nearest one (s).
STAMP_TOLERANCE = 0.05
# A frame further than this from the nearest odometry message (s) is counted as lying in a gap.
ODOMETRY_GAP = 0.5


def transform_matrix(translation, quaternion_xyzw) -> np.ndarray:
    """(3,) translation and (4,) quaternion (x, y, z, w) -> 4x4."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, float)).as_matrix()
    T[:3, 3] = np.asarray(translation, float)
    return T


def matrix_to_translation_quaternion(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(T[:3, 3], float), Rotation.from_matrix(T[:3, :3]).as_quat()


def _strip(frame: str) -> str:
    return frame.lstrip("/")  # ROS 1 frame ids may start with '/'


@dataclass
class _Edge:
    parent: str
    stamps: np.ndarray  # (N,) sorted; empty for a static edge
    poses: np.ndarray  # (N, 4, 4) T_parent_child; (1, 4, 4) for a static edge

    @property
    def static(self) -> bool:
        return len(self.stamps) == 0

    def at(self, t: np.ndarray) -> np.ndarray:
        if self.static or len(self.stamps) == 1:
            return np.repeat(self.poses[:1], len(t), axis=0)
        q = np.clip(t, self.stamps[0], self.stamps[-1])
        out = np.tile(np.eye(4), (len(q), 1, 1))
        out[:, :3, :3] = Slerp(self.stamps, Rotation.from_matrix(self.poses[:, :3, :3]))(q).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(q, self.stamps, self.poses[:, k, 3])
        return out


@dataclass
class FrameTree:
    """The transforms of one recording: static edges (/tf_static) and time-varying ones (/tf, odometry)."""

    _static: dict = field(default_factory=dict)  # child -> (parent, T)
    _dynamic: dict = field(default_factory=dict)  # child -> (parent, [stamps], [T])
    _edges: dict | None = None

    def add(self, parent: str, child: str, T: np.ndarray, stamp: float | None = None) -> None:
        """One transform T_parent_child; stamp None: static."""
        parent, child = _strip(parent), _strip(child)
        if not parent or not child or parent == child:
            return
        self._edges = None
        if stamp is None:
            self._static[child] = (parent, np.asarray(T, float))
            return
        _, stamps, poses = self._dynamic.setdefault(child, (parent, [], []))
        if self._dynamic[child][0] != parent:  # a frame re-parented mid-recording: keep the first parent
            return
        stamps.append(float(stamp))
        poses.append(np.asarray(T, float))

    def edges(self) -> dict[str, _Edge]:
        if self._edges is None:
            edges = {}
            for child, (parent, stamps, poses) in self._dynamic.items():
                order = np.argsort(stamps, kind="stable")
                s = np.asarray(stamps, float)[order]
                keep = np.concatenate([[True], np.diff(s) > 0])  # a repeated stamp keeps its first transform
                edges[child] = _Edge(parent, s[keep], np.asarray(poses)[order][keep])
            for child, (parent, T) in self._static.items():
                edges[child] = _Edge(parent, np.zeros(0), T[None])  # static wins over a dynamic duplicate
            self._edges = edges
        return self._edges

    def frames(self) -> set[str]:
        e = self.edges()
        return set(e) | {x.parent for x in e.values()}

    def chain(self, frame: str) -> list[str]:
        """`frame` and its ancestors up to the root of its tree."""
        e, out = self.edges(), [_strip(frame)]
        while out[-1] in e and e[out[-1]].parent not in out:
            out.append(e[out[-1]].parent)
        return out

    def root(self, frame: str) -> str:
        return self.chain(frame)[-1]

    def _to_ancestor(self, frame: str, ancestor: str, t: np.ndarray, static_only: bool) -> np.ndarray | None:
        """(N, 4, 4) T_ancestor_frame at stamps t, or None where the path needs a dynamic edge and static_only."""
        e, out = self.edges(), np.repeat(np.eye(4)[None], len(t), axis=0)
        node = _strip(frame)
        while node != ancestor:
            edge = e[node]
            if static_only and not edge.static:
                return None
            out = edge.at(t) @ out
            node = edge.parent
        return out

    def lookup(self, target: str, source: str, t, static_only: bool = False) -> np.ndarray | None:
        """(N, 4, 4) T_target_source at stamps t (None where the frames are not connected, or where static_only
        and the path holds a time-varying edge)."""
        t = np.atleast_1d(np.asarray(t, float))
        up_s, up_t = self.chain(source), self.chain(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            return None
        a = self._to_ancestor(source, common, t, static_only)
        b = self._to_ancestor(target, common, t, static_only)
        if a is None or b is None:
            return None
        return np.linalg.inv(b) @ a

    def is_static_path(self, target: str, source: str) -> bool:
        return self.lookup(target, source, [0.0], static_only=True) is not None

    def coverage(self, target: str, source: str) -> tuple[float, float, np.ndarray]:
        """(first, last, all stamps) of the time-varying edges between two connected frames; (-inf, inf, []) for a
        static path."""
        up_s, up_t = self.chain(source), self.chain(target)
        common = next(f for f in up_s if f in up_t)
        path = up_s[: up_s.index(common)] + up_t[: up_t.index(common)]
        e = self.edges()
        stamps = [e[f].stamps for f in path if not e[f].static]
        if not stamps:
            return -np.inf, np.inf, np.zeros(0)
        return max(s[0] for s in stamps), min(s[-1] for s in stamps), np.unique(np.concatenate(stamps))


class TransformPoses:
    """The lidar's poses T_root_lidar = T_root_base(t) @ T_base_lidar from a recording's odometry, with the
    interface of sogm.importers.poses_in.PoseSource (`for_frames`, `frames_in_gaps`, `describe`)."""

    kind = "odometry"
    optional = False  # True: where it does not cover every frame, the import leaves the poses to the annotation

    def __init__(self, tree: FrameTree, root: str, base: str, lidar: str, topic: str, where):
        self.tree, self.root, self.base, self.lidar, self.topic = tree, root, base, lidar, topic
        self.path = where  # named in messages, as a pose file would be
        self.first, self.last, self.stamps = tree.coverage(root, lidar)

    def describe(self) -> str:
        return f"odometry {self.root} -> {self.base} from {self.topic}, with the mount {self.base} -> {self.lidar}"

    def for_frames(self, stamps: np.ndarray, indices: np.ndarray | None = None, n_source: int | None = None):
        stamps = np.asarray(stamps, float)
        outside = (stamps < self.first - STAMP_TOLERANCE) | (stamps > self.last + STAMP_TOLERANCE)
        if outside.any():
            raise SogmError(f"{int(outside.sum())} of {len(stamps)} frame stamps (e.g. {stamps[outside][0]:.6f}) lie "
                            f"outside the odometry's stamps {self.first:.6f}..{self.last:.6f} on {self.topic}; "
                            "import with --odometry none", self.path)
        return self.tree.lookup(self.root, self.lidar, stamps)

    def frames_in_gaps(self, stamps: np.ndarray) -> int:
        if len(self.stamps) < 2:
            return 0
        s = np.asarray(stamps, float)
        k = np.clip(np.searchsorted(self.stamps, s), 1, len(self.stamps) - 1)
        nearest = np.minimum(np.abs(self.stamps[k] - s), np.abs(s - self.stamps[k - 1]))
        return int(np.sum(nearest > ODOMETRY_GAP))

    def covers(self, first: float, last: float) -> bool:
        return self.first - STAMP_TOLERANCE <= first and last <= self.last + STAMP_TOLERANCE
