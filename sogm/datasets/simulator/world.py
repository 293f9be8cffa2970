"""Static worlds: permanent structure from a layout family, movable objects per session.

A world is a list of `Thing`s (a wall, a pillar, a table, ...). Each thing has a label (permanent or
movable), a reflectivity and mesh parts (vertical prisms). Things that reach below `BLOCK_HEIGHT`
also have a 2D footprint (an oriented rectangle or a circle) that blocks people and the robot.

Layouts are described as a union of free rectangles (rooms, corridors, door openings); walls of a
given thickness are generated around that union, so every layout family shares one wall builder.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from sogm.datasets.simulator import geometry
from sogm.errors import SogmError
from sogm.io import write_json
from sogm.labels import Label

LAYOUTS = ("office", "atrium", "hub", "warehouse")
BLOCK_HEIGHT = 1.9  # parts whose bottom is below this block navigation (people and robot)
RASTER = 0.1  # m, resolution of the free-space raster used to build walls


@dataclass
class Part:
    """A vertical prism: centre (x, y), heights z0..z1, half extents (hx, hy), yaw; sides 4 = box."""

    x: float
    y: float
    z0: float
    z1: float
    hx: float
    hy: float
    yaw: float = 0.0
    sides: int = 4


@dataclass
class Thing:
    name: str  # wall, pillar, counter, ceiling, table, chair, box, cart, shelf, bench
    label: int  # sogm.labels.Label
    reflectivity: float
    parts: list[Part]
    # footprint: ("box", x, y, hx, hy, yaw) or ("circle", x, y, r) or None (does not block)
    footprint: tuple | None = None
    uid: int = -1  # stable identity of a movable thing across sessions (-1 for permanent)


@dataclass
class World:
    """Permanent structure + the movable things of one session. Units m, z up, ground at z = 0."""

    layout: str
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the building
    things: list[Thing]
    ceiling: float | None
    floor_reflectivity: float
    seed: int = 0
    rooms: list = field(default_factory=list)  # free-floor rectangles [x0, y0, x1, y1]; outside is blocked
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    # ---- geometry -------------------------------------------------------------------------
    def meshes_by_label(self) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """{label: (vertices, triangles, thing index per triangle)} for ground, permanent, movable."""
        out = {}
        x0, y0, x1, y1 = self.bounds
        ground = geometry.quad(x0 - 60, y0 - 60, x1 + 60, y1 + 60, 0.0, up=True)
        out[int(Label.GROUND)] = (*ground, np.full(2, -1, np.int32))
        for label in (Label.PERMANENT, Label.MOVABLE):
            meshes, owners = [], []
            for k, t in enumerate(self.things):
                if t.label != label:
                    continue
                for sides in sorted({p.sides for p in t.parts}):
                    ps = [p for p in t.parts if p.sides == sides]
                    meshes.append(_parts_mesh(ps, sides))
                    owners.append(k)
            v, f, src = geometry.merge(meshes)
            out[int(label)] = (v, f, np.asarray(owners, np.int32)[src] if len(src) else src)
        return out

    def footprints(self) -> tuple[np.ndarray, np.ndarray]:
        """Blocking footprints: boxes (B, 5) [x, y, hx, hy, yaw] and circles (C, 3) [x, y, r]."""
        if "fp" not in self._cache:
            boxes = [f[1:] for t in self.things if t.footprint and t.footprint[0] == "box" for f in [t.footprint]]
            circles = [f[1:] for t in self.things if t.footprint and t.footprint[0] == "circle" for f in [t.footprint]]
            self._cache["fp"] = (np.array(boxes, float).reshape(-1, 5), np.array(circles, float).reshape(-1, 3))
        return self._cache["fp"]

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Exact signed 2D distance (m) from points (N, 2) to the nearest blocking footprint.

        Negative inside an obstacle. Points outside the building bounds count as inside walls.
        """
        xy = np.atleast_2d(np.asarray(xy, float))
        d = np.full(len(xy), np.inf)
        boxes, circles = self.footprints()
        for chunk in range(0, len(xy), 4096):
            p = xy[chunk:chunk + 4096]
            if len(boxes):
                c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
                dx = p[:, None, 0] - boxes[None, :, 0]
                dy = p[:, None, 1] - boxes[None, :, 1]
                lx = np.abs(c * dx + s * dy) - boxes[:, 2]
                ly = np.abs(-s * dx + c * dy) - boxes[:, 3]
                outside = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
                inside = np.minimum(np.maximum(lx, ly), 0)
                d[chunk:chunk + 4096] = np.minimum(d[chunk:chunk + 4096], (outside + inside).min(1))
            if len(circles):
                dc = np.hypot(p[:, None, 0] - circles[:, 0], p[:, None, 1] - circles[:, 1]) - circles[:, 2]
                d[chunk:chunk + 4096] = np.minimum(d[chunk:chunk + 4096], dc.min(1))
        x0, y0, x1, y1 = self.bounds
        edge = np.minimum.reduce([xy[:, 0] - x0, xy[:, 1] - y0, x1 - xy[:, 0], y1 - xy[:, 1]])
        return np.minimum(d, edge)

    def occupancy(self, resolution: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """Blocked cells (H, W) bool, row = y, and the world xy of cell (0, 0)'s centre."""
        key = ("occ", resolution)
        if key not in self._cache:
            x0, y0, x1, y1 = self.bounds
            w, h = int(np.ceil((x1 - x0) / resolution)), int(np.ceil((y1 - y0) / resolution))
            origin = np.array([x0 + resolution / 2, y0 + resolution / 2])
            occ = np.zeros((h, w), bool)
            if self.rooms:  # everything outside the building's floor is blocked
                occ[:] = True
                for a, b, c, d in self.rooms:
                    j0, j1 = int(np.ceil((b - origin[1]) / resolution)), int(np.floor((d - origin[1]) / resolution)) + 1
                    i0, i1 = int(np.ceil((a - origin[0]) / resolution)), int(np.floor((c - origin[0]) / resolution)) + 1
                    occ[max(j0, 0):max(j1, 0), max(i0, 0):max(i1, 0)] = False
            boxes, circles = self.footprints()
            _rasterize(occ, origin, resolution, list(boxes) + list(circles))
            occ[0, :] = occ[-1, :] = True
            occ[:, 0] = occ[:, -1] = True
            self._cache[key] = (occ, origin)
        return self._cache[key]

    def with_thing(self, thing: "Thing") -> "World":
        """A copy with one more thing; the occupancy raster is updated incrementally."""
        w = World(self.layout, self.bounds, self.things + [thing], self.ceiling, self.floor_reflectivity, self.seed,
                  self.rooms)
        if "keep_clear" in self._cache:
            w._cache["keep_clear"] = self._cache["keep_clear"]
        if ("occ", RASTER) in self._cache and thing.footprint is not None:
            fp = [np.array(thing.footprint[1:], float)]
            occ, origin = self._cache[("occ", RASTER)]
            occ = occ.copy()
            _rasterize(occ, origin, RASTER, fp)
            w._cache[("occ", RASTER)] = (occ, origin)
            for key, mask in self._cache.items():  # inflated masks too, so connectivity checks stay cheap
                if isinstance(key, tuple) and key[0] == "blocked":
                    mask = mask.copy()
                    _rasterize(mask, origin, RASTER, fp, pad=key[1])
                    w._cache[key] = mask
        return w

    def blocked(self, inflate: float) -> np.ndarray:
        """Cells (on the 0.1 m raster) whose centre is closer than `inflate` to an obstacle, (H, W) bool."""
        key = ("blocked", inflate)
        if key not in self._cache:
            occ, _ = self.occupancy(RASTER)
            self._cache[key] = ndimage.distance_transform_edt(~occ) * RASTER - RASTER / 2 < inflate
        return self._cache[key]

    def free_component(self, inflate: float, resolution: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """Cells whose centre is >= `inflate` from every obstacle and connected to the largest such region."""
        if resolution != RASTER:
            raise SogmError(f"free_component works on the {RASTER} m raster, got resolution {resolution}")
        key = ("comp", inflate)
        if key not in self._cache:
            _, origin = self.occupancy(RASTER)
            lab, n = ndimage.label(~self.blocked(inflate))
            if n == 0:
                raise SogmError(f"world has no free space for a body of radius {inflate} m")
            sizes = np.bincount(lab.ravel())[1:]
            self._cache[key] = (lab == 1 + int(np.argmax(sizes)), origin)
        return self._cache[key]

    def sample_free(self, rng: np.random.Generator, n: int, inflate: float, min_sep: float = 0.0,
                    avoid: np.ndarray | None = None, avoid_dist: float = 0.0,
                    near: np.ndarray | None = None, near_dist: float = 8.0) -> np.ndarray:
        """n points (n, 2) in the largest free component, pairwise >= min_sep apart, >= avoid_dist from
        `avoid` and, if `near` (M, 2) is given, within near_dist of one of those points."""
        comp, origin = self.free_component(inflate)
        cells = np.argwhere(comp)
        if near is not None and len(near):
            cxy = origin + RASTER * cells[:, ::-1]
            d = np.min(np.hypot(cxy[:, None, 0] - near[None, :, 0], cxy[:, None, 1] - near[None, :, 1]), 1)
            if (d <= near_dist).any():
                cells = cells[d <= near_dist]
        pts: list[np.ndarray] = []
        tries = 0
        while len(pts) < n and tries < 50 * n + 100:
            tries += 1
            j, i = cells[rng.integers(len(cells))]
            p = origin + RASTER * np.array([i, j]) + rng.uniform(-0.03, 0.03, 2)
            if pts and min_sep > 0 and np.min(np.hypot(*(np.array(pts) - p).T)) < min_sep:
                continue
            if avoid is not None and len(avoid) and np.min(np.hypot(*(np.atleast_2d(avoid) - p).T)) < avoid_dist:
                continue
            pts.append(p)
        return np.array(pts).reshape(-1, 2)

    # ---- persistence ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"layout": self.layout, "bounds": list(self.bounds), "ceiling": self.ceiling,
                "floor_reflectivity": self.floor_reflectivity, "seed": self.seed, "block_height": BLOCK_HEIGHT,
                "rooms": [list(r) for r in self.rooms],
                "label_names": {int(v): v.name.lower() for v in Label},
                "things": [asdict(t) for t in self.things]}

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "World":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            things = [Thing(t["name"], t["label"], t["reflectivity"], [Part(**p) for p in t["parts"]],
                            tuple(t["footprint"]) if t["footprint"] else None, t.get("uid", -1))
                      for t in d["things"]]
            return cls(d["layout"], tuple(d["bounds"]), things, d["ceiling"], d["floor_reflectivity"], d.get("seed", 0),
                       [tuple(r) for r in d.get("rooms", [])])
        except FileNotFoundError:
            raise SogmError("world file not found", path) from None
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise SogmError(f"corrupt world file: {e}", path) from None


def _rasterize(occ: np.ndarray, origin: np.ndarray, res: float, footprints: list[np.ndarray],
               pad: float | None = None) -> None:
    """Mark cells whose centre lies within `pad` (default half a cell) of a footprint
    ([x, y, hx, hy, yaw] or [x, y, r])."""
    pad = res / 2 if pad is None else pad
    h, w = occ.shape
    for fp in footprints:
        r = (np.hypot(fp[2], fp[3]) if len(fp) == 5 else fp[2]) + pad
        i0 = max(int((fp[0] - r - origin[0]) / res), 0)
        i1 = min(int((fp[0] + r - origin[0]) / res) + 2, w)
        j0 = max(int((fp[1] - r - origin[1]) / res), 0)
        j1 = min(int((fp[1] + r - origin[1]) / res) + 2, h)
        if i0 >= i1 or j0 >= j1:
            continue
        gx, gy = np.meshgrid(origin[0] + res * np.arange(i0, i1), origin[1] + res * np.arange(j0, j1))
        if len(fp) == 5:
            c, s = np.cos(fp[4]), np.sin(fp[4])
            lx = np.abs(c * (gx - fp[0]) + s * (gy - fp[1])) - fp[2]
            ly = np.abs(-s * (gx - fp[0]) + c * (gy - fp[1])) - fp[3]
            inside = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0)) <= pad
        else:
            inside = np.hypot(gx - fp[0], gy - fp[1]) <= fp[2] + pad
        occ[j0:j1, i0:i1] |= inside


def _parts_mesh(parts: list[Part], sides: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[p.x, p.y, p.z0, p.z1, p.hx, p.hy, p.yaw] for p in parts], float)
    return geometry.prisms(a[:, :2], a[:, 2], a[:, 3], a[:, 4:6], a[:, 6], sides)


# ============================================================================================
# Permanent structure
# ============================================================================================

def _snap(v: float) -> float:
    return round(v / RASTER) * RASTER


class _Plan:
    """Free rectangles, keep-clear zones (doors, corridor centres) and extra permanent things."""

    def __init__(self):
        self.free: list[tuple[float, float, float, float]] = []
        self.keep_clear: list[tuple[float, float, float, float]] = []
        self.things: list[Thing] = []

    def room(self, x0, y0, x1, y1):
        self.free.append(tuple(_snap(v) for v in (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))))

    def door(self, x0, y0, x1, y1, margin: float = 0.9):
        self.room(x0, y0, x1, y1)
        self.keep_clear.append((min(x0, x1) - margin, min(y0, y1) - margin, max(x0, x1) + margin, max(y0, y1) + margin))


def _walls(plan: _Plan, thickness: float, height: float, rng: np.random.Generator) -> tuple[list[Thing], tuple]:
    """Walls of `thickness` around the union of free rectangles, decomposed into boxes."""
    xs = [r[0] for r in plan.free] + [r[2] for r in plan.free]
    ys = [r[1] for r in plan.free] + [r[3] for r in plan.free]
    pad = thickness + 2 * RASTER
    x0, y0, x1, y1 = min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad
    w, h = int(round((x1 - x0) / RASTER)), int(round((y1 - y0) / RASTER))
    free = np.zeros((h, w), bool)
    for a, b, c, d in plan.free:
        free[int(round((b - y0) / RASTER)):int(round((d - y0) / RASTER)),
             int(round((a - x0) / RASTER)):int(round((c - x0) / RASTER))] = True
    k = max(int(round(thickness / RASTER)), 1)
    wall = ndimage.binary_dilation(free, np.ones((2 * k + 1, 2 * k + 1), bool)) & ~free
    things = []
    # greedy decomposition: maximal horizontal runs, extended downwards while identical
    todo = wall.copy()
    refl = rng.uniform(0.35, 0.8)
    while todo.any():
        j, i = np.argwhere(todo)[0]
        i1 = i
        while i1 < w and todo[j, i1]:
            i1 += 1
        j1 = j + 1
        while j1 < h and todo[j1, i:i1].all():
            j1 += 1
        todo[j:j1, i:i1] = False
        cx, cy = x0 + RASTER * (i + i1) / 2, y0 + RASTER * (j + j1) / 2
        hx, hy = RASTER * (i1 - i) / 2, RASTER * (j1 - j) / 2
        # a few wall pieces are dark or glossy (few returns), as real buildings have
        r = refl if rng.random() > 0.08 else rng.uniform(0.03, 0.08)
        things.append(Thing("wall", int(Label.PERMANENT), float(r), [Part(cx, cy, 0.0, height, hx, hy)],
                            ("box", cx, cy, hx, hy, 0.0)))
    return things, (x0, y0, x1, y1)


def _pillar(rng, x, y, height, round_: bool | None = None) -> Thing:
    round_ = rng.random() < 0.5 if round_ is None else round_
    r = float(rng.uniform(0.18, 0.35))
    refl = float(rng.uniform(0.3, 0.8))
    if round_:
        return Thing("pillar", int(Label.PERMANENT), refl, [Part(x, y, 0.0, height, r, r, 0.0, 16)], ("circle", x, y, r))
    return Thing("pillar", int(Label.PERMANENT), refl, [Part(x, y, 0.0, height, r, r)], ("box", x, y, r, r, 0.0))


def _office(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A central corridor with rooms on both sides, each with a door; some open-plan rooms."""
    length = rng.uniform(22, 34)
    cw = rng.uniform(2.2, 3.2)
    depth_lo, depth_hi = rng.uniform(4.0, 6.5), rng.uniform(4.0, 6.5)
    plan.room(0, 0, length, cw)
    plan.keep_clear.append((0, cw / 2 - 0.5, length, cw / 2 + 0.5))
    for side in (-1, 1):
        depth = depth_lo if side < 0 else depth_hi
        ya, yb = (cw + t, cw + t + depth) if side > 0 else (-t - depth, -t)
        x = 0.0
        while x < length - 2.5:
            wroom = min(rng.uniform(3.5, 7.5), length - x)
            if length - x - wroom < 2.5:
                wroom = length - x
            plan.room(x, ya, x + wroom, yb)
            dw = rng.uniform(0.9, 1.5)
            dx = rng.uniform(x + 0.3, x + wroom - dw - 0.3)
            plan.door(dx, -t, dx + dw, 0) if side < 0 else plan.door(dx, cw, dx + dw, cw + t)
            if rng.random() < 0.3:  # open-plan: merge with the next room (no divider)
                plan.room(x + wroom - 0.5, ya, x + wroom + t + 0.5, yb)
            elif rng.random() < 0.3:  # inner door to the neighbour
                dy = rng.uniform(ya + 0.5, yb - 1.6)
                plan.door(x + wroom, dy, x + wroom + t, dy + 1.0)
            x += wroom + t
    if rng.random() < 0.5:  # a lobby at one end of the corridor
        lx = -rng.uniform(4, 7)
        plan.room(lx, -depth_lo - t, 0, cw + t + depth_hi)


def _atrium(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A large hall with a grid of pillars, counters/planters, and side rooms behind doors."""
    w, h = rng.uniform(18, 30), rng.uniform(14, 24)
    plan.room(0, 0, w, h)
    step = rng.uniform(4.5, 7.5)
    round_ = rng.random() < 0.5
    for x in np.arange(step, w - step / 2, step):
        for y in np.arange(step, h - step / 2, step):
            if rng.random() < 0.85:
                plan.things.append(_pillar(rng, float(x), float(y), 8.0, round_))
    for _ in range(rng.integers(1, 4)):  # counters, planters, benches: permanent, low
        cx, cy = rng.uniform(2, w - 2), rng.uniform(2, h - 2)
        hx, hy, hz = rng.uniform(0.4, 1.8), rng.uniform(0.3, 0.6), rng.uniform(0.45, 1.15)
        if any(abs(p.parts[0].x - cx) < hx + 1.2 and abs(p.parts[0].y - cy) < hy + 1.2 for p in plan.things):
            continue
        yaw = float(rng.choice([0.0, np.pi / 2]))
        fhx, fhy = (hx, hy) if yaw == 0 else (hy, hx)
        plan.things.append(Thing("counter", int(Label.PERMANENT), float(rng.uniform(0.2, 0.7)),
                                 [Part(cx, cy, 0.0, hz, hx, hy, yaw)], ("box", cx, cy, fhx, fhy, 0.0)))
    # side rooms along one or two walls
    for side in rng.choice(4, size=rng.integers(1, 3), replace=False):
        d = rng.uniform(3.5, 5.5)
        span = w if side in (0, 1) else h
        x = rng.uniform(0, 2)
        while x < span - 4:
            rw = rng.uniform(3.5, 6)
            if x + rw > span:
                break
            dw = rng.uniform(0.9, 1.6)
            dx = rng.uniform(x + 0.3, x + rw - dw - 0.3)
            if side == 0:
                plan.room(x, -t - d, x + rw, -t); plan.door(dx, -t, dx + dw, 0)
            elif side == 1:
                plan.room(x, h + t, x + rw, h + t + d); plan.door(dx, h, dx + dw, h + t)
            elif side == 2:
                plan.room(-t - d, x, -t, x + rw); plan.door(-t, dx, 0, dx + dw)
            else:
                plan.room(w + t, x, w + t + d, x + rw); plan.door(w, dx, w + t, dx + dw)
            x += rw + t


def _hub(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A central hall with 3-4 corridors radiating out, ending in rooms or dead ends."""
    s = rng.uniform(8, 12)
    plan.room(-s / 2, -s / 2, s / 2, s / 2)
    for _ in range(rng.integers(1, 4)):
        plan.things.append(_pillar(rng, float(rng.uniform(-s / 3, s / 3)), float(rng.uniform(-s / 3, s / 3)), 4.0))
    dirs = rng.choice(4, size=rng.integers(3, 5), replace=False)
    for d in dirs:
        cw, cl = rng.uniform(2.0, 3.5), rng.uniform(7, 13)
        off = rng.uniform(-s / 2 + cw / 2 + 0.5, s / 2 - cw / 2 - 0.5)
        rw, rd = rng.uniform(4, 7), rng.uniform(4, 7)
        has_room = rng.random() < 0.8
        dw = rng.uniform(0.9, 1.5)
        # corridor along +x, then rotate by d * 90 degrees
        rects = [("room", s / 2 - 0.2, off - cw / 2, s / 2 + cl, off + cw / 2)]
        keep = [(s / 2 - 1, off - 0.5, s / 2 + cl, off + 0.5)]
        if has_room:
            rects.append(("door", s / 2 + cl, off - dw / 2, s / 2 + cl + t, off + dw / 2))
            rects.append(("room", s / 2 + cl + t, off - rw / 2, s / 2 + cl + t + rd, off + rw / 2))
        c, si = [(1, 0), (0, 1), (-1, 0), (0, -1)][d]
        rot = lambda x, y: (c * x - si * y, si * x + c * y)  # noqa: E731
        for kind, a, b, cc, dd in rects:
            (p, q), (r_, u) = rot(a, b), rot(cc, dd)
            (plan.door if kind == "door" else plan.room)(p, q, r_, u)
        for a, b, cc, dd in keep:
            (p, q), (r_, u) = rot(a, b), rot(cc, dd)
            plan.keep_clear.append((min(p, r_), min(q, u), max(p, r_), max(q, u)))


def _warehouse(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A hall with rows of tall shelving, cross aisles, and an office room in a corner."""
    w, h = rng.uniform(20, 32), rng.uniform(16, 26)
    plan.room(0, 0, w, h)
    depth, aisle = rng.uniform(0.8, 1.2), rng.uniform(2.0, 3.0)
    margin, cross = rng.uniform(2.5, 3.5), rng.uniform(2.5, 3.5)
    y = margin
    while y + depth < h - margin:
        x0, x1 = margin, w - margin
        mid = rng.uniform(x0 + 4, x1 - 4) if x1 - x0 > 10 else None
        spans = [(x0, mid - cross / 2), (mid + cross / 2, x1)] if mid is not None else [(x0, x1)]
        hz = float(rng.uniform(2.0, 3.2))
        for a, b in spans:
            if b - a < 1.5:
                continue
            cx, cy, hx, hy = (a + b) / 2, y + depth / 2, (b - a) / 2, depth / 2
            # a shelf: uprights and boards seen as one block with a ragged front (goods of varying depth)
            parts = [Part(cx, cy, 0.0, hz, hx, hy * 0.7)]
            nb = max(int((b - a) / 1.2), 1)
            for k in range(nb):
                gx = a + (k + 0.5) * (b - a) / nb
                for lvl in range(int(hz / 0.7)):
                    gd = float(rng.uniform(0.5, 1.0)) * hy
                    parts.append(Part(float(gx), cy, 0.05 + 0.7 * lvl, 0.05 + 0.7 * lvl + float(rng.uniform(0.3, 0.6)),
                                      0.45 * (b - a) / nb, gd))
            plan.things.append(Thing("shelf", int(Label.PERMANENT), float(rng.uniform(0.2, 0.7)), parts,
                                     ("box", cx, cy, hx, hy, 0.0)))
        if mid is not None:
            plan.keep_clear.append((mid - cross / 2, y - 0.3, mid + cross / 2, y + depth + 0.3))
        y += depth + aisle
    plan.keep_clear.append((0, 0, w, margin - 0.4))
    plan.keep_clear.append((0, h - margin + 0.4, w, h))
    rw, rd = rng.uniform(4, 6), rng.uniform(3.5, 5)  # an office in a corner, door onto the hall
    plan.room(w + t, 0, w + t + rd, rw)
    dy = rng.uniform(0.4, rw - 1.5)
    plan.door(w, dy, w + t, dy + 1.0)


def permanent_world(seed: int, layout: str | None = None) -> World:
    """The permanent structure of world `seed` (shared by all sessions); layout family chosen by seed."""
    rng = np.random.default_rng([seed, 0x5106])
    pick = LAYOUTS[int(rng.integers(3))]
    if np.random.default_rng([seed, 0x3A7]).random() < 0.25:  # own stream: other seeds keep their worlds
        pick = "warehouse"
    layout = layout or pick
    if layout not in LAYOUTS:
        raise SogmError(f"unknown layout {layout!r} (choose from {', '.join(LAYOUTS)})")
    t = float(_snap(rng.uniform(0.15, 0.3)))
    plan = _Plan()
    {"office": _office, "atrium": _atrium, "hub": _hub, "warehouse": _warehouse}[layout](rng, plan, t)
    ceiling = None if layout == "atrium" and rng.random() < 0.5 else float(rng.uniform(2.6, 3.4) if layout != "atrium" else rng.uniform(5, 9))
    height = ceiling if ceiling is not None else float(rng.uniform(2.5, 4.0))
    walls, bounds = _walls(plan, t, height, rng)
    things = walls + plan.things
    if ceiling is not None:
        x0, y0, x1, y1 = bounds
        things.append(Thing("ceiling", int(Label.PERMANENT), float(rng.uniform(0.5, 0.85)),
                            [Part((x0 + x1) / 2, (y0 + y1) / 2, ceiling, ceiling + 0.1, (x1 - x0) / 2, (y1 - y0) / 2)]))
    world = World(layout, bounds, things, ceiling, float(rng.uniform(0.15, 0.5)), seed, list(plan.free))
    world._cache["keep_clear"] = np.array(plan.keep_clear, float).reshape(-1, 4)
    return world


# ============================================================================================
# Movable objects
# ============================================================================================

MOVABLE_KINDS = ("table", "chair", "box", "cart", "cabinet")


def make_movable(kind: str, x: float, y: float, yaw: float, rng: np.random.Generator, uid: int,
                 dims: dict | None = None) -> Thing:
    """A movable thing of `kind` centred at (x, y). `dims` (from an earlier session) keeps its shape."""
    d = dict(dims or {})
    if kind == "table":
        d.setdefault("hx", float(rng.uniform(0.4, 0.9))); d.setdefault("hy", float(rng.uniform(0.3, 0.45)))
        d.setdefault("h", float(rng.uniform(0.7, 0.78))); d.setdefault("r", float(rng.uniform(0.05, 0.7)))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, h - 0.04, h, hx, hy)]
        parts += [_local(x, y, yaw, sx * (hx - 0.05), sy * (hy - 0.05), 0, h - 0.04, 0.025, 0.025)
                  for sx in (-1, 1) for sy in (-1, 1)]
    elif kind == "chair":
        d.setdefault("s", float(rng.uniform(0.2, 0.25))); d.setdefault("r", float(rng.uniform(0.04, 0.4)))
        s = d["s"]
        parts = [_local(x, y, yaw, 0, 0, 0.42, 0.47, s, s), _local(x, y, yaw, -s + 0.02, 0, 0.47, 0.9, 0.02, s)]
        parts += [_local(x, y, yaw, sx * (s - 0.03), sy * (s - 0.03), 0, 0.42, 0.015, 0.015)
                  for sx in (-1, 1) for sy in (-1, 1)]
        hx = hy = s
    elif kind == "box":
        d.setdefault("hx", float(rng.uniform(0.15, 0.4))); d.setdefault("hy", float(rng.uniform(0.15, 0.4)))
        d.setdefault("h", float(rng.uniform(0.25, 0.9))); d.setdefault("r", float(rng.uniform(0.3, 0.7)))
        d.setdefault("stack", bool(rng.random() < 0.3))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, 0, h, hx, hy)]
        if d["stack"]:
            parts.append(_local(x, y, yaw + 0.2, 0.03, -0.02, h, h + 0.6 * h, 0.75 * hx, 0.75 * hy))
    elif kind == "cart":
        d.setdefault("hx", float(rng.uniform(0.35, 0.55))); d.setdefault("hy", float(rng.uniform(0.25, 0.35)))
        d.setdefault("r", float(rng.uniform(0.2, 0.9)))
        hx, hy = d["hx"], d["hy"]
        parts = [_local(x, y, yaw, 0, 0, 0.15, 0.2, hx, hy), _local(x, y, yaw, 0, 0, 0.75, 0.8, hx, hy),
                 _local(x, y, yaw, -hx + 0.02, 0, 0.8, 1.0, 0.02, hy)]
        parts += [_local(x, y, yaw, sx * (hx - 0.03), sy * (hy - 0.03), 0.0, 0.75, 0.015, 0.015)
                  for sx in (-1, 1) for sy in (-1, 1)]
    elif kind == "cabinet":
        d.setdefault("hx", float(rng.uniform(0.3, 0.6))); d.setdefault("hy", float(rng.uniform(0.2, 0.3)))
        d.setdefault("h", float(rng.uniform(1.0, 1.9))); d.setdefault("r", float(rng.uniform(0.1, 0.8)))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, 0.02, h, hx, hy)]
    else:
        raise SogmError(f"unknown movable kind {kind!r}")
    t = Thing(kind, int(Label.MOVABLE), d["r"], parts, ("box", x, y, hx, hy, yaw), uid)
    t.dims = d  # type: ignore[attr-defined]  # kept in memory only, to re-create the same object elsewhere
    return t


def _local(x, y, yaw, lx, ly, z0, z1, hx, hy) -> Part:
    c, s = np.cos(yaw), np.sin(yaw)
    return Part(float(x + c * lx - s * ly), float(y + s * lx + c * ly), float(z0), float(z1), float(hx), float(hy), float(yaw))


def _fits(world: World, thing: Thing, keep_clear: np.ndarray, gap: float) -> bool:
    _, x, y, hx, hy, yaw = thing.footprint
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    ex, ey = c * hx + s * hy, s * hx + c * hy  # axis-aligned half extents
    if len(keep_clear):
        k = keep_clear
        if np.any((x + ex > k[:, 0]) & (x - ex < k[:, 2]) & (y + ey > k[:, 1]) & (y - ey < k[:, 3])):
            return False
    corners = np.array([[x + a * ex, y + b * ey] for a in (-1, 0, 1) for b in (-1, 0, 1)])
    return bool(world.clearance(corners).min() > gap and world.clearance([[x, y]])[0] > max(ex, ey) + gap)


def _try_place(world: World, rng, kind, uid, keep_clear, near: np.ndarray | None = None, radius: float = 3.0,
               dims: dict | None = None, tries: int = 30) -> Thing | None:
    comp, origin = world.free_component(0.45)
    cells = np.argwhere(comp)
    for _ in range(tries):
        if near is None:
            j, i = cells[rng.integers(len(cells))]
            p = origin + RASTER * np.array([i, j])
        else:
            p = near + rng.uniform(-radius, radius, 2)
        # most objects stand against a wall, aligned with it; some stand free at any angle
        yaw = float(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.normal(0, 0.05))
        if rng.random() < 0.3:
            yaw = float(rng.uniform(-np.pi, np.pi))
        t = make_movable(kind, float(p[0]), float(p[1]), yaw, rng, uid, dims)
        gap = 0.08 if kind == "chair" else 0.12
        if _fits(world, t, keep_clear, gap):
            return t
    return None


def _add(world: World, thing: Thing, min_component: int) -> World | None:
    """`world` plus `thing`, unless the thing splits the robot's free space (None then)."""
    trial = world.with_thing(thing)
    comp, _ = trial.free_component(0.45)
    return trial if comp.sum() >= min_component else None


def _base_arrangement(base: World, seed: int, density: float) -> list[Thing]:
    """The movable things of session 0, placed once per (world, seed, density) and cached."""
    key = ("base_movables", seed, density)
    if key in base._cache:
        return base._cache[key]
    keep_clear = base._cache.get("keep_clear", np.zeros((0, 4)))
    free_cells = int(base.free_component(0.45)[0].sum())
    rng = np.random.default_rng([seed, 0x30B])
    n = int(round(density * free_cells * RASTER ** 2 / 18))
    kinds = rng.choice(MOVABLE_KINDS, size=n, p=[0.2, 0.3, 0.25, 0.1, 0.15])
    world, things = base, []
    floor = free_cells * 0.9 - 40
    for uid, kind in enumerate(kinds):
        t = _try_place(world, rng, str(kind), uid, keep_clear)
        nw = _add(world, t, floor) if t is not None else None
        if nw is None:
            continue
        world = nw
        things.append(t)
        if kind == "table":  # chairs around tables
            for k in range(int(rng.integers(0, 4))):
                c = _try_place(world, rng, "chair", 1000 + 10 * uid + k, keep_clear,
                               near=np.array(t.footprint[1:3]), radius=1.2)
                nw = _add(world, c, floor) if c is not None else None
                if nw is not None:
                    world = nw
                    things.append(c)
    base._cache[key] = things
    return things


def session_world(base: World, seed: int, session: int, density: float = 1.0) -> World:
    """The world of one session: permanent structure + movable things.

    Session 0 holds the base arrangement; later sessions keep, move, remove and add things (seeded by
    (seed, session)), as furniture moves between visits. `density` scales the number of things.
    """
    keep_clear = base._cache.get("keep_clear", np.zeros((0, 4)))
    base_things = _base_arrangement(base, seed, density)
    free_cells = int(base.free_component(0.45)[0].sum())
    floor = free_cells * 0.9 - 40
    world = base
    if session == 0:
        for t in base_things:
            world = world.with_thing(t)
        return _fresh(world)
    rng = np.random.default_rng([seed, 0x30B, session])
    fate = rng.random(len(base_things))
    moved = []
    for t, f in zip(base_things, fate):
        if f < 0.25:  # removed
            continue
        if f < 0.6:  # moved (near or anywhere)
            moved.append(t)
            continue
        if f < 0.75 and t.name == "chair":  # nudged
            fx, fy = t.footprint[1] + rng.normal(0, 0.2), t.footprint[2] + rng.normal(0, 0.2)
            nt = make_movable("chair", fx, fy, t.footprint[5] + rng.normal(0, 0.3), rng, t.uid, t.dims)
            nw = _add(world, nt, floor) if _fits(world, nt, keep_clear, 0.05) else None
            if nw is not None:
                world = nw
                continue
        nw = _add(world, t, floor) if _fits(world, t, keep_clear, 0.0) else None
        world = nw or world
    for t in moved:
        near = None if rng.random() < 0.5 else np.array(t.footprint[1:3])
        nt = _try_place(world, rng, t.name, t.uid, keep_clear, near=near, dims=t.dims)
        nw = _add(world, nt, floor) if nt is not None else None
        world = nw or world
    for k in range(int(rng.poisson(max(1.0, 0.25 * len(base_things))))):  # new things
        nt = _try_place(world, rng, str(rng.choice(MOVABLE_KINDS)), 10000 * session + k, keep_clear)
        nw = _add(world, nt, floor) if nt is not None else None
        world = nw or world
    return _fresh(world)


def _fresh(world: World) -> World:
    """Drop incrementally updated inflation masks: later queries recompute them exactly the same way
    whatever was asked before, so results never depend on call history (determinism)."""
    world._cache = {k: v for k, v in world._cache.items() if k == "keep_clear" or (isinstance(k, tuple) and k[0] == "occ")}
    return world
