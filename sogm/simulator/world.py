"""Static worlds: permanent structure from a layout family, movable objects per session.

A world is a list of `Thing`s (a wall, a pillar, a table, ...). Each thing has a label (permanent or
movable), a reflectivity and mesh parts (vertical prisms). Things that reach below `BLOCK_HEIGHT`
also have a 2D footprint (an oriented rectangle or a circle) that blocks people and the robot.

Permanent structure comes from sogm.simulator.layouts, movable things from .furniture.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

import sogm.simulator.geometry as geometry
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import write_json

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
    label: int  # sogm.core.classes.Label
    reflectivity: float
    parts: list[Part]
    # footprint: ("box", x, y, hx, hy, yaw) or ("circle", x, y, r) or None (does not block)
    footprint: tuple | None = None
    uid: int = -1  # stable identity of a movable thing across sessions (-1 for permanent)
    transmit: float = 0.0  # glass: the chance that a ray passes through (it returns only near normal incidence)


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
                            tuple(t["footprint"]) if t["footprint"] else None, t.get("uid", -1),
                            t.get("transmit", 0.0))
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
