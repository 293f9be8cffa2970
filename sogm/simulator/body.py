"""People as a lidar sees them: legs and arms that swing with the gait, hips, chest and head.

All parts are low-poly prisms (see geometry.py), built for every person at once.
"""

from __future__ import annotations

import numpy as np

import sogm.simulator.geometry as geometry

LIMB_SIDES, TRUNK_SIDES = 6, 8
LIMBS, TRUNKS = 4, 3  # two legs + two arms; hips, chest, head
TRIS_LIMB = 4 * LIMB_SIDES - 4
TRIS_TRUNK = 4 * TRUNK_SIDES - 4


def people_mesh(xy: np.ndarray, heading: np.ndarray, phase: np.ndarray, swing: np.ndarray,
                height: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Meshes of P people.

    xy (P, 2) ground position, heading (P,) facing direction (rad), phase (P,) gait phase (rad),
    swing (P,) leg swing amplitude (rad, 0 standing), height (P,) m, width (P,) shoulder width m.
    Returns vertices (V, 3) float32, triangles (F, 3) uint32 and the person index of each triangle (F,).
    """
    P = len(xy)
    if P == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), np.zeros(0, np.int64)
    H = height
    theta = swing * np.sin(phase)
    hip_y = 0.22 * width
    arm_y = 0.5 * width + 0.045
    # limbs: [left leg, right leg, left arm, right arm], offsets (forward, left) in the body frame
    off = np.stack([np.stack([np.zeros(P), hip_y], -1), np.stack([np.zeros(P), -hip_y], -1),
                    np.stack([np.zeros(P), arm_y], -1), np.stack([np.zeros(P), -arm_y], -1)], 1)  # (P, 4, 2)
    z_top = np.stack([0.5 * H, 0.5 * H, 0.8 * H, 0.8 * H], 1)
    z_bot = np.stack([0.02 * H, 0.02 * H, 0.44 * H, 0.44 * H], 1)
    tilt = np.stack([theta, -theta, -0.7 * theta, 0.7 * theta], 1)
    half = np.stack([np.full(P, 0.07), np.full(P, 0.065)], -1)
    limb_half = np.stack([half, half, 0.7 * half, 0.7 * half], 1)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    cx = xy[:, None, 0] + c * off[..., 0] - s * off[..., 1]
    cy = xy[:, None, 1] + s * off[..., 0] + c * off[..., 1]
    yaw = np.repeat(heading[:, None], LIMBS, 1)
    v1, f1 = geometry.prisms(np.stack([cx, cy], -1).reshape(-1, 2), z_bot.ravel(), z_top.ravel(),
                             limb_half.reshape(-1, 2), yaw.ravel(), LIMB_SIDES, tilt.ravel(), z_top.ravel())
    # trunk: hips, chest, head (the head slightly forward)
    t_off = np.stack([np.zeros(P), np.zeros(P), np.full(P, 0.03)], 1)
    tx = xy[:, None, 0] + c * t_off
    ty = xy[:, None, 1] + s * t_off
    t_bot = np.stack([0.47 * H, 0.6 * H, H - 0.24], 1)
    t_top = np.stack([0.6 * H, 0.8 * H, H], 1)
    t_half = np.stack([np.stack([np.full(P, 0.12), 0.38 * width], -1),
                       np.stack([np.full(P, 0.13), 0.5 * width], -1),
                       np.stack([np.full(P, 0.1), np.full(P, 0.085)], -1)], 1)
    v2, f2 = geometry.prisms(np.stack([tx, ty], -1).reshape(-1, 2), t_bot.ravel(), t_top.ravel(),
                             t_half.reshape(-1, 2), np.repeat(heading[:, None], TRUNKS, 1).ravel(), TRUNK_SIDES)
    owner = np.concatenate([np.repeat(np.arange(P), LIMBS * TRIS_LIMB), np.repeat(np.arange(P), TRUNKS * TRIS_TRUNK)])
    return (np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)]).astype(np.uint32), owner)
