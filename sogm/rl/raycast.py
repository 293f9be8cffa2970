"""The planar scan: rays from the robot against line segments (the sides of walls and furniture) and discs
(pillars and people), exact and vectorised with numpy.

A segment or disc is only intersected with the beams inside its angular span as seen from the robot, so a step
costs about (beams x the few segments each beam crosses), not (beams x every segment of the building).
Static geometry comes in two kinds (StaticScene):
- "footprint": the 2D footprints that block the robot and people (World.footprints: boxes and circles), the
  geometry collisions are judged on. A 3D sweep's points between the floor and head height, projected to the
  plane, see the same outlines (a table's top as well as its legs).
- "slice": the world's parts cut at one height (the lidar's), what a planar lidar mounted there sees: table legs,
  not table tops. The 3D simulator's horizontal ring agrees with it (tests/test_rl.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sogm.core.errors import SogmError

TWO_PI = 2.0 * np.pi
SCAN_GEOMETRIES = ("footprint", "slice")


@dataclass
class StaticScene:
    """Segments (S, 4) [x1, y1, x2, y2], the sides of closed counter-clockwise polygons (outward normal on the
    right of p1 -> p2), discs (C, 3) [x, y, r], and `glass` (S,) for segments of glass panes."""

    segments: np.ndarray
    discs: np.ndarray
    glass: np.ndarray


def _box_segments(x: float, y: float, hx: float, hy: float, yaw: float) -> np.ndarray:
    return _polygon_segments(np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]), x, y, yaw)


def _polygon_segments(local: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """(K, 4) sides of a counter-clockwise polygon given in its own frame, placed at (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], -1)
    return np.concatenate([pts, np.roll(pts, -1, axis=0)], 1)


def static_scene(world, geometry: str = "footprint", height: float = 0.6) -> StaticScene:
    """The world's static geometry as the scan sees it (module docstring). height: the slice's (m)."""
    if geometry not in SCAN_GEOMETRIES:
        raise SogmError(f"scan geometry must be one of {', '.join(SCAN_GEOMETRIES)}, got {geometry!r}")
    segs, glass, discs = [], [], []
    x0, y0, x1, y1 = world.bounds  # World.clearance counts everything outside the bounds as wall
    segs.append(_polygon_segments(np.array([[x0, y0], [x0, y1], [x1, y1], [x1, y0]]), 0.0, 0.0, 0.0))
    glass.append(np.zeros(4, bool))
    for t in world.things:
        pane = t.transmit > 0
        if geometry == "footprint":
            if t.footprint is None:
                continue
            if t.footprint[0] == "circle":
                discs.append(t.footprint[1:4])
                continue
            s = _box_segments(*t.footprint[1:6])
        else:
            parts = [p for p in t.parts if p.z0 <= height <= p.z1]
            if not parts:
                continue
            s = np.concatenate([_part_segments(p) for p in parts])
        segs.append(s)
        glass.append(np.full(len(s), pane))
    return StaticScene(np.concatenate(segs).astype(float), np.array(discs, float).reshape(-1, 3),
                       np.concatenate(glass))


def _part_segments(p) -> np.ndarray:
    """The outline of a prism part (sogm.simulator.geometry.prism_template: a box spans [-hx, hx] x [-hy, hy], a
    regular polygon has circumradius (hx, hy))."""
    if p.sides == 4:
        return _box_segments(p.x, p.y, p.hx, p.hy, p.yaw)
    a = TWO_PI * np.arange(p.sides) / p.sides
    return _polygon_segments(np.stack([p.hx * np.cos(a), p.hy * np.sin(a)], -1), p.x, p.y, p.yaw)


def _span_pairs(u0: np.ndarray, du: np.ndarray, beams: int) -> tuple[np.ndarray, np.ndarray]:
    """(item, beam) pairs for items covering beam positions u0 .. u0 + du (du >= 0, in beam units, wrapping)."""
    first = np.ceil(u0).astype(np.int64)
    count = np.maximum(np.floor(u0 + du).astype(np.int64) - first + 1, 0)
    item = np.repeat(np.arange(len(u0)), count)
    offset = np.arange(len(item)) - np.repeat(np.cumsum(count) - count, count)
    return item, (first[item] + offset) % beams


def cast(origin: np.ndarray, yaw: float, beams: int, max_range: float, scene: StaticScene,
         people: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (B,) of `beams` rays from `origin` (2,), beam i at yaw + 2 pi i / beams (counter-clockwise, beam 0
    straight ahead), max_range where nothing is hit; and what each hit (B,): -1 nothing, 0 .. S-1 a segment,
    S .. S+C-1 a static disc, S+C+a person a. people: (A, 3) [x, y, r] discs."""
    ranges = np.full(beams, float(max_range))
    hit = np.full(beams, -1, np.int64)
    step = TWO_PI / beams
    _cast_segments(origin, yaw, step, max_range, scene.segments, ranges, hit)
    discs = scene.discs if people is None or not len(people) else np.concatenate([scene.discs, people])
    _cast_discs(origin, yaw, step, max_range, discs, len(scene.segments), ranges, hit)
    return ranges, hit


def _nearest(ranges: np.ndarray, hit: np.ndarray, beam: np.ndarray, t: np.ndarray, ids: np.ndarray) -> None:
    """Keep, per beam, the nearest of the candidate hits (beam, t, ids) and of what it already holds."""
    if not len(t):
        return
    order = np.lexsort((t, beam))  # per beam, nearest first
    beam, t, ids = beam[order], t[order], ids[order]
    first = np.ones(len(beam), bool)
    first[1:] = beam[1:] != beam[:-1]
    beam, t, ids = beam[first], t[first], ids[first]
    closer = t < ranges[beam]
    ranges[beam[closer]], hit[beam[closer]] = t[closer], ids[closer]


def _cast_segments(origin, yaw, step, max_range, seg, ranges, hit) -> None:
    p1, p2 = seg[:, :2] - origin, seg[:, 2:] - origin
    d = p2 - p1
    # front faces only (the robot on the outer side of the side), within range of the robot
    front = d[:, 0] * p1[:, 1] - d[:, 1] * p1[:, 0] > 0.0
    along = np.clip(-(p1 * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    near = np.hypot(*(p1 + along[:, None] * d).T) < max_range
    keep = np.flatnonzero(front & near)
    if not len(keep):
        return
    p1, p2, d = p1[keep], p2[keep], d[keep]
    u1 = ((np.arctan2(p1[:, 1], p1[:, 0]) - yaw) / step) % (TWO_PI / step)
    u2 = ((np.arctan2(p2[:, 1], p2[:, 0]) - yaw) / step) % (TWO_PI / step)
    n = TWO_PI / step
    du = (u1 - u2) % n  # a front face is seen counter-clockwise from p2 to p1
    item, beam = _span_pairs(u2, du, int(round(n)))
    a = yaw + beam * step
    ray = np.stack([np.cos(a), np.sin(a)], -1)
    q1, dd = p1[item], d[item]
    den = ray[:, 0] * dd[:, 1] - ray[:, 1] * dd[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (q1[:, 0] * dd[:, 1] - q1[:, 1] * dd[:, 0]) / den
        s = (q1[:, 0] * ray[:, 1] - q1[:, 1] * ray[:, 0]) / den
    ok = np.isfinite(t) & (t > 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
    _nearest(ranges, hit, beam[ok], t[ok], keep[item[ok]])


def _cast_discs(origin, yaw, step, max_range, discs, offset, ranges, hit) -> None:
    if not len(discs):
        return
    rel = discs[:, :2] - origin
    dist = np.hypot(rel[:, 0], rel[:, 1])
    r = discs[:, 2]
    keep = np.flatnonzero((dist - r < max_range) & (dist > r))  # a disc around the robot: its own overlap
    if not len(keep):
        return
    rel, dist, r = rel[keep], dist[keep], r[keep]
    n = TWO_PI / step
    half = np.arcsin(np.clip(r / dist, 0.0, 1.0)) / step
    centre = ((np.arctan2(rel[:, 1], rel[:, 0]) - yaw) / step) % n
    item, beam = _span_pairs(centre - half, 2 * half, int(round(n)))
    a = yaw + beam * step
    proj = np.cos(a) * rel[item, 0] + np.sin(a) * rel[item, 1]
    disc = proj ** 2 - dist[item] ** 2 + r[item] ** 2
    ok = disc >= 0
    t = proj[ok] - np.sqrt(disc[ok])
    _nearest(ranges, hit, beam[ok], t, offset + keep[item[ok]])
