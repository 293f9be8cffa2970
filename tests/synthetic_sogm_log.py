"""A small synthetic log with gt labels and poses, for the SOGM label / sample / evaluation tests.

Not a simulator: surfaces are sampled directly (no ray casting). A square room (permanent walls), a box
(movable), people walking straight at constant velocity (dynamic), a flat ground; the robot drives along x
while turning slowly. Every quantity is known in closed form, so tests can check cells exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.classes import Label
from sogm.data.log import Frame, Log

SENSOR_HEIGHT = 0.6


def robot_pose(t: float, speed: float = 0.3, yaw_rate: float = 0.05) -> np.ndarray:
    """T_world_sensor at time t (s)."""
    yaw = yaw_rate * t
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [-2.0 + speed * t, 0.3, SENSOR_HEIGHT]
    return pose


def people_positions(t: float) -> np.ndarray:
    """(P, 2) world (x, y) of the people at time t: two walk in x, one in y, one stands still."""
    start = np.array([[-4.0, 2.0], [4.0, -2.5], [1.0, -4.0], [3.0, 3.0]])
    vel = np.array([[1.2, 0.0], [-1.0, 0.0], [0.0, 1.1], [0.0, 0.0]])
    return start + vel * t


def world_points(t: float, rng: np.random.Generator, people: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in the world and their Label at time t."""
    parts, labels = [], []
    # walls of a 14 m square room, 2 m high
    n = 1500
    s = rng.uniform(-7, 7, n)
    z = rng.uniform(0, 2, n)
    side = rng.integers(0, 4, n)
    x = np.where(side == 0, -7, np.where(side == 1, 7, s))
    y = np.where(side == 2, -7, np.where(side == 3, 7, s))
    parts.append(np.column_stack([x, y, z]))
    labels.append(np.full(n, Label.PERMANENT))
    # a pillar (permanent) and a box (movable)
    a = rng.uniform(0, 2 * np.pi, 300)
    parts.append(np.column_stack([2.0 + 0.3 * np.cos(a), 1.0 + 0.3 * np.sin(a), rng.uniform(0, 2, 300)]))
    labels.append(np.full(300, Label.PERMANENT))
    b = rng.uniform(-0.4, 0.4, (400, 2))
    parts.append(np.column_stack([-1.0 + b[:, 0], -2.0 + b[:, 1], rng.uniform(0, 0.8, 400)]))
    labels.append(np.full(400, Label.MOVABLE))
    # people: cylinders of radius 0.25 m, 1.7 m high
    for p in people_positions(t) if people else []:
        a = rng.uniform(0, 2 * np.pi, 200)
        parts.append(np.column_stack([p[0] + 0.25 * np.cos(a), p[1] + 0.25 * np.sin(a), rng.uniform(0.1, 1.7, 200)]))
        labels.append(np.full(200, Label.DYNAMIC))
    # ground
    g = rng.uniform(-7, 7, (2000, 2))
    parts.append(np.column_stack([g, np.zeros(2000)]))
    labels.append(np.full(2000, Label.GROUND))
    return np.concatenate(parts), np.concatenate(labels).astype(np.uint8)


def make_log(root: str | Path, sessions: int = 2, frames: int = 30, seed: int = 0, rate: float = 10.0,
             empty_sessions: tuple[int, ...] = ()) -> Log:
    """Write a log of `sessions` sessions of `frames` frames (10 Hz) with gt labels and gt poses.
    Sessions listed in empty_sessions have no people."""
    log = Log(root, create=True)
    rng = np.random.default_rng(seed)
    for k in range(sessions):
        session = log.new_session(f"s{k:02d}", {"role": "map" if k == 0 else "run", "source": "synthetic"})
        t0 = 100.0 * k
        stamps = t0 + np.arange(frames) / rate
        poses = []
        for j, stamp in enumerate(stamps):
            t = stamp - t0 + 0.7 * k  # people start elsewhere in each session
            pose = robot_pose(t)
            pts, labels = world_points(t, rng, people=k not in empty_sessions)
            inv = np.linalg.inv(pose)
            local = (pts @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
            session.write_frame(Frame(float(stamp), local))
            session.write_gt_labels(float(stamp), labels)
            poses.append(pose)
        session.write_poses(stamps, np.array(poses), gt=True)
    return log
