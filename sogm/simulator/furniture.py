"""Movable things (tables, chairs, boxes, carts, cabinets; parked cars in a street): placed per world, then kept,
moved, removed or added between sessions, never blocking doors, aisles or the robot's free space."""

from __future__ import annotations

import numpy as np

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.simulator.world import RASTER, Part, Thing, World

MOVABLE_KINDS = ("table", "chair", "box", "cart", "cabinet")


def make_movable(kind: str, x: float, y: float, yaw: float, rng: np.random.Generator, uid: int,
                 dims: dict | None = None) -> Thing:
    """A movable thing of `kind` centred at (x, y). `dims` (from an earlier session) keeps its shape."""
    d = dict(dims or {})
    if kind == "table":
        d.setdefault("hx", float(rng.uniform(0.4, 0.9)))
        d.setdefault("hy", float(rng.uniform(0.3, 0.45)))
        d.setdefault("h", float(rng.uniform(0.7, 0.78)))
        d.setdefault("r", float(rng.uniform(0.05, 0.7)))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, h - 0.04, h, hx, hy)]
        parts += [_local(x, y, yaw, sx * (hx - 0.05), sy * (hy - 0.05), 0, h - 0.04, 0.025, 0.025)
                  for sx in (-1, 1) for sy in (-1, 1)]
    elif kind == "chair":
        d.setdefault("s", float(rng.uniform(0.2, 0.25)))
        d.setdefault("r", float(rng.uniform(0.04, 0.4)))
        s = d["s"]
        parts = [_local(x, y, yaw, 0, 0, 0.42, 0.47, s, s), _local(x, y, yaw, -s + 0.02, 0, 0.47, 0.9, 0.02, s)]
        parts += [_local(x, y, yaw, sx * (s - 0.03), sy * (s - 0.03), 0, 0.42, 0.015, 0.015)
                  for sx in (-1, 1) for sy in (-1, 1)]
        hx = hy = s
    elif kind == "box":
        d.setdefault("hx", float(rng.uniform(0.15, 0.4)))
        d.setdefault("hy", float(rng.uniform(0.15, 0.4)))
        d.setdefault("h", float(rng.uniform(0.25, 0.9)))
        d.setdefault("r", float(rng.uniform(0.3, 0.7)))
        d.setdefault("stack", bool(rng.random() < 0.3))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, 0, h, hx, hy)]
        if d["stack"]:
            parts.append(_local(x, y, yaw + 0.2, 0.03, -0.02, h, h + 0.6 * h, 0.75 * hx, 0.75 * hy))
    elif kind == "cart":
        d.setdefault("hx", float(rng.uniform(0.35, 0.55)))
        d.setdefault("hy", float(rng.uniform(0.25, 0.35)))
        d.setdefault("r", float(rng.uniform(0.2, 0.9)))
        hx, hy = d["hx"], d["hy"]
        parts = [_local(x, y, yaw, 0, 0, 0.15, 0.2, hx, hy), _local(x, y, yaw, 0, 0, 0.75, 0.8, hx, hy),
                 _local(x, y, yaw, -hx + 0.02, 0, 0.8, 1.0, 0.02, hy)]
        parts += [_local(x, y, yaw, sx * (hx - 0.03), sy * (hy - 0.03), 0.0, 0.75, 0.015, 0.015)
                  for sx in (-1, 1) for sy in (-1, 1)]
    elif kind == "car":  # a body above its wheels and a cabin; rays pass under it between the wheels
        d.setdefault("hx", float(rng.uniform(1.9, 2.4)))
        d.setdefault("hy", float(rng.uniform(0.85, 0.95)))
        d.setdefault("h", float(rng.uniform(1.4, 1.7)))
        d.setdefault("r", float(rng.uniform(0.1, 0.9)))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = car_parts(x, y, yaw, hx, hy, h)
    elif kind == "cabinet":
        d.setdefault("hx", float(rng.uniform(0.3, 0.6)))
        d.setdefault("hy", float(rng.uniform(0.2, 0.3)))
        d.setdefault("h", float(rng.uniform(1.0, 1.9)))
        d.setdefault("r", float(rng.uniform(0.1, 0.8)))
        hx, hy, h = d["hx"], d["hy"], d["h"]
        parts = [_local(x, y, yaw, 0, 0, 0.02, h, hx, hy)]
    else:
        raise SogmError(f"unknown movable kind {kind!r}")
    t = Thing(kind, int(Label.MOVABLE), d["r"], parts, ("box", x, y, hx, hy, yaw), uid)
    t.dims = d  # type: ignore[attr-defined]  # kept in memory only, to re-create the same object elsewhere
    return t


def car_parts(x, y, yaw, hx, hy, h) -> list[Part]:
    """A car's boxes: four wheels, the body from 0.3 to 0.55 h, the cabin above it (a parked or a moving one)."""
    parts = [_local(x, y, yaw, sx * (hx - 0.5), sy * (hy - 0.15), 0.0, 0.3, 0.3, 0.12)
             for sx in (-1, 1) for sy in (-1, 1)]
    return parts + [_local(x, y, yaw, 0, 0, 0.3, 0.55 * h, hx, hy),
                    _local(x, y, yaw, -0.1 * hx, 0, 0.55 * h, h, 0.55 * hx, 0.92 * hy)]


def _local(x, y, yaw, lx, ly, z0, z1, hx, hy) -> Part:
    c, s = np.cos(yaw), np.sin(yaw)
    return Part(float(x + c * lx - s * ly), float(y + s * lx + c * ly), float(z0), float(z1), float(hx), float(hy),
                float(yaw))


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
    if "traffic" in base._cache:
        return _parked(base, seed, session)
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


def _parked(base: World, seed: int, session: int) -> World:
    """A street's movables: cars in its parking slots. Session 0 fills 60 % of the slots; in each later session
    half of those cars have left and other cars fill 30 % of the free slots (the same car keeps its shape)."""
    slots = base._cache["traffic"]["parking"]
    rng0 = np.random.default_rng([seed, 0xCA5])
    cars = {i: make_movable("car", x, y, yaw + rng0.normal(0, 0.03), rng0, i)
            for i, (x, y, yaw) in enumerate(slots) if rng0.random() < 0.6}
    if session > 0:
        rng = np.random.default_rng([seed, 0xCA5, session])
        stay = {i: c for i, c in cars.items() if rng.random() < 0.5}
        for i, (x, y, yaw) in enumerate(slots):
            if i not in cars and rng.random() < 0.3:
                stay[i] = make_movable("car", x, y, yaw + rng.normal(0, 0.03), rng, 10000 * session + i)
        cars = stay
    world = base
    for i in sorted(cars):
        world = world.with_thing(cars[i])
    return _fresh(world)


def _fresh(world: World) -> World:
    """Drop incrementally updated inflation masks: later queries recompute them exactly the same way
    whatever was asked before, so results never depend on call history (determinism)."""
    world._cache = {k: v for k, v in world._cache.items()
                    if k == "keep_clear" or (isinstance(k, tuple) and k[0] == "occ")}
    return world
