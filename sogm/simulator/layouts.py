"""Permanent structure: layout families (office, atrium, corridor hub, warehouse), chosen by seed, and an outdoor
street crossing (only when asked for: `layout="street"`).

A layout is a union of free rectangles (rooms, corridors, door openings) plus permanent things
(pillars, counters, shelves); walls of one thickness are generated around that union, so every family
shares one wall builder. Outer walls may have windows (rays leave the building there).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.simulator.world import RASTER, Part, Thing, World

LAYOUTS = ("office", "atrium", "hub", "warehouse", "street")  # the seed picks among the first four


def _snap(v: float) -> float:
    return round(v / RASTER) * RASTER


class _Plan:
    """Free rectangles, keep-clear zones (doors, corridor centres) and extra permanent things."""

    def __init__(self):
        self.free: list[tuple[float, float, float, float]] = []
        self.keep_clear: list[tuple[float, float, float, float]] = []
        self.things: list[Thing] = []
        # places of interest (kind, x, y): where people go (sogm.simulator.places); recording them draws nothing
        self.places: list[tuple[str, float, float]] = []

    def place(self, kind: str, x: float, y: float) -> None:
        self.places.append((kind, float(x), float(y)))

    def room(self, x0, y0, x1, y1):
        self.free.append(tuple(_snap(v) for v in (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))))

    def door(self, x0, y0, x1, y1, margin: float = 0.9):
        self.room(x0, y0, x1, y1)
        self.place("door", (x0 + x1) / 2, (y0 + y1) / 2)
        self.keep_clear.append((min(x0, x1) - margin, min(y0, y1) - margin, max(x0, x1) + margin, max(y0, y1) + margin))


def _walls(plan: _Plan, thickness: float, height: float, rng: np.random.Generator,
           rng_windows: np.random.Generator | None = None) -> tuple[list[Thing], tuple]:
    """Walls of `thickness` around the union of free rectangles, decomposed into boxes.

    With rng_windows, about half of the long outer wall pieces get windows: openings between a sill and
    a lintel through which rays leave the building (no return), as real facades do.
    """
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
    lab, _ = ndimage.label(~(free | wall))
    exterior = lab == lab[0, 0]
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
        parts = [Part(cx, cy, 0.0, height, hx, hy)]
        outer = exterior[max(j - 1, 0):j1 + 1, max(i - 1, 0):i1 + 1].any()
        transmit = 0.0
        if rng_windows is not None and outer and max(hx, hy) > 1.5 and rng_windows.random() < 0.5:
            parts = _windowed(cx, cy, hx, hy, height, rng_windows)
        elif rng_windows is not None and not outer and max(hx, hy) > 1.0 and rng_windows.random() < 0.25:
            transmit, r = float(rng_windows.uniform(0.6, 0.9)), float(rng_windows.uniform(0.03, 0.1))  # glass
        things.append(Thing("glass" if transmit else "wall", int(Label.PERMANENT), float(r), parts,
                            ("box", cx, cy, hx, hy, 0.0), transmit=transmit))
    return things, (x0, y0, x1, y1)


def _windowed(cx, cy, hx, hy, height, rng) -> list[Part]:
    """A wall piece as piers and windows along its length (sill 0.8-1.0 m, lintel 2.0-2.3 m)."""
    along_x = hx >= hy
    lo, hi = (cx - hx, cx + hx) if along_x else (cy - hy, cy + hy)
    sill, lintel = float(rng.uniform(0.8, 1.0)), float(min(rng.uniform(2.0, 2.3), height - 0.2))
    parts, a = [], lo
    while a < hi - 1e-6:
        pier = min(float(rng.uniform(0.5, 1.2)), hi - a)
        win = min(float(rng.uniform(1.2, 2.5)), hi - a - pier)
        if win < 0.6:  # too short for a window: solid to the end
            pier, win = hi - a, 0.0
        segs = [(a, a + pier, 0.0, height)]
        if win > 0:
            segs += [(a + pier, a + pier + win, 0.0, sill), (a + pier, a + pier + win, lintel, height)]
        for s0, s1, z0, z1 in segs:
            m, half = (s0 + s1) / 2, (s1 - s0) / 2
            parts.append(Part(m, cy, z0, z1, half, hy) if along_x else Part(cx, m, z0, z1, hx, half))
        a += pier + win
    return parts


def _pillar(rng, x, y, height, round_: bool | None = None) -> Thing:
    round_ = rng.random() < 0.5 if round_ is None else round_
    r = float(rng.uniform(0.18, 0.35))
    refl = float(rng.uniform(0.3, 0.8))
    if round_:
        return Thing("pillar", int(Label.PERMANENT), refl, [Part(x, y, 0.0, height, r, r, 0.0, 16)],
                     ("circle", x, y, r))
    return Thing("pillar", int(Label.PERMANENT), refl, [Part(x, y, 0.0, height, r, r)], ("box", x, y, r, r, 0.0))


def _office(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A central corridor with rooms on both sides, each with a door; some open-plan rooms."""
    length = rng.uniform(22, 34)
    cw = rng.uniform(2.2, 3.2)
    depth_lo, depth_hi = rng.uniform(4.0, 6.5), rng.uniform(4.0, 6.5)
    plan.room(0, 0, length, cw)
    plan.keep_clear.append((0, cw / 2 - 0.5, length, cw / 2 + 0.5))
    plan.place("corridor_end", 0.8, cw / 2)
    plan.place("corridor_end", length - 0.8, cw / 2)
    for side in (-1, 1):
        depth = depth_lo if side < 0 else depth_hi
        ya, yb = (cw + t, cw + t + depth) if side > 0 else (-t - depth, -t)
        x = 0.0
        while x < length - 2.5:
            wroom = min(rng.uniform(3.5, 7.5), length - x)
            if length - x - wroom < 2.5:
                wroom = length - x
            plan.room(x, ya, x + wroom, yb)
            for k in range(1 + (wroom > 5.5)):  # desks: one or two per room, towards its far wall
                plan.place("desk", x + wroom * (k + 1) / (2 + (wroom > 5.5)), (ya + yb) / 2 + side * 0.15 * depth)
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
        plan.place("hall", lx / 2, cw / 2)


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
        for s in (-1, 1):  # people are served on both long sides
            plan.place("counter", *((cx, cy + s * (fhy + 0.55)) if fhx >= fhy else (cx + s * (fhx + 0.55), cy)))
    plan.place("hall", w / 2, 1.5)
    plan.place("hall", w / 2, h - 1.5)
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
                plan.room(x, -t - d, x + rw, -t)
                plan.door(dx, -t, dx + dw, 0)
            elif side == 1:
                plan.room(x, h + t, x + rw, h + t + d)
                plan.door(dx, h, dx + dw, h + t)
            elif side == 2:
                plan.room(-t - d, x, -t, x + rw)
                plan.door(-t, dx, 0, dx + dw)
            else:
                plan.room(w + t, x, w + t + d, x + rw)
                plan.door(w, dx, w + t, dx + dw)
            r0, r1, r2, r3 = plan.free[-2]  # the room just added (its door came after it)
            plan.place("desk", (r0 + r2) / 2, (r1 + r3) / 2)
            x += rw + t


def _hub(rng: np.random.Generator, plan: _Plan, t: float) -> None:
    """A central hall with 3-4 corridors radiating out, ending in rooms or dead ends."""
    s = rng.uniform(8, 12)
    plan.room(-s / 2, -s / 2, s / 2, s / 2)
    plan.place("hall", 0.0, 0.0)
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
        # a corridor leads to a room (a desk in it) or ends at a lift, where people wait
        plan.place("corridor_end" if has_room else "lift", *rot(s / 2 + cl - 0.8, off))
        if has_room:
            plan.place("desk", *rot(s / 2 + cl + t + rd / 2, off))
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
            plan.place("shelf", cx, y - 0.55)  # picking from the shelf's two fronts
            plan.place("shelf", cx, y + depth + 0.55)
        if mid is not None:
            plan.keep_clear.append((mid - cross / 2, y - 0.3, mid + cross / 2, y + depth + 0.3))
        y += depth + aisle
    plan.keep_clear.append((0, 0, w, margin - 0.4))
    plan.keep_clear.append((0, h - margin + 0.4, w, h))
    for px, py in ((1.0, margin / 2), (w - 1.0, margin / 2), (1.0, h - margin / 2), (w - 1.0, h - margin / 2)):
        plan.place("corridor_end", px, py)  # the main aisles' ends (loading bays)
    rw, rd = rng.uniform(4, 6), rng.uniform(3.5, 5)  # an office in a corner, door onto the hall
    plan.room(w + t, 0, w + t + rd, rw)
    dy = rng.uniform(0.4, rw - 1.5)
    plan.door(w, dy, w + t, dy + 1.0)
    plan.place("desk", w + t + rd / 2, rw / 2)


def _street(rng: np.random.Generator, plan: _Plan, t: float) -> dict:
    """Two streets crossing, between facades: two-lane roads with parking strips along the curbs, sidewalks with
    poles and trees. Returns the lanes (start, end) of moving traffic and the parking slots (x, y, yaw) that
    sogm.simulator.traffic fills."""
    length, width = rng.uniform(70, 90), rng.uniform(18, 22)  # the main street along x, facade to facade
    cross_at, cross_len, cross_w = rng.uniform(0.4, 0.6) * length, rng.uniform(50, 70), rng.uniform(16, 20)
    road, lane = 2 * 3.2 + 2 * 2.2, 1.6  # two 3.2 m lanes and two 2.2 m parking strips; lane centre 1.6 m off
    plan.room(0, -width / 2, length, width / 2)
    plan.room(cross_at - cross_w / 2, -cross_len / 2, cross_at + cross_w / 2, cross_len / 2)
    lanes = [((0.0, -lane), (length, -lane)), ((length, lane), (0.0, lane)),
             ((cross_at + lane, -cross_len / 2), (cross_at + lane, cross_len / 2)),
             ((cross_at - lane, cross_len / 2), (cross_at - lane, -cross_len / 2))]
    slots = []
    for along in np.arange(3.0, length - 3.0, 5.5):  # parallel parking, clear of the crossing
        if abs(along - cross_at) > cross_w / 2 + 3.0:
            slots += [(along, side * (road / 2 - 1.1), 0.0) for side in (-1, 1)]
    for along in np.arange(-cross_len / 2 + 3.0, cross_len / 2 - 3.0, 5.5):
        if abs(along) > width / 2 + 3.0:
            slots += [(cross_at + side * (road / 2 - 1.1), along, np.pi / 2) for side in (-1, 1)]
    plan.keep_clear += [(0, -road / 2, length, road / 2),
                        (cross_at - road / 2, -cross_len / 2, cross_at + road / 2, cross_len / 2)]
    # poles and trees on the sidewalks, 0.6 m from the curb
    def kerb_things(points):
        for x, y in points:
            if rng.random() < 0.5:
                plan.things.append(_pillar(rng, float(x), float(y), float(rng.uniform(4.0, 7.0)), round_=True))
            else:  # a tree: a trunk, and a crown above head height that does not block the way
                r, top = float(rng.uniform(1.2, 2.2)), float(rng.uniform(4.5, 7.0))
                plan.things.append(Thing("tree", int(Label.PERMANENT), float(rng.uniform(0.2, 0.5)),
                                         [Part(float(x), float(y), 0.0, 2.6, 0.15, 0.15, 0.0, 8),
                                          Part(float(x), float(y), 2.6, top, r, r, 0.0, 8)],
                                         ("circle", float(x), float(y), 0.15)))
    off = road / 2 + 0.6
    kerb_things([(a, side * off) for a in np.arange(rng.uniform(4, 10), length, rng.uniform(10, 16))
                 for side in (-1, 1) if abs(a - cross_at) > cross_w / 2 + 1.0])
    kerb_things([(cross_at + side * off, a) for a in np.arange(-cross_len / 2 + rng.uniform(4, 8), cross_len / 2,
                                                                rng.uniform(10, 16))
                 for side in (-1, 1) if abs(a) > width / 2 + 1.0])
    for x, y in ((1.0, -width / 2 + 1.0), (1.0, width / 2 - 1.0), (length - 1.0, -width / 2 + 1.0),
                 (length - 1.0, width / 2 - 1.0), (cross_at, -cross_len / 2 + 1.0), (cross_at, cross_len / 2 - 1.0)):
        plan.place("corridor_end", x, y)  # where the sidewalks leave the scene
    return {"lanes": lanes, "parking": slots}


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
    build = {"office": _office, "atrium": _atrium, "hub": _hub, "warehouse": _warehouse, "street": _street}[layout]
    traffic = build(rng, plan, t)
    if layout == "street":  # open sky, facades of several storeys
        ceiling, height = None, float(rng.uniform(9.0, 16.0))
    else:
        ceiling = (None if layout == "atrium" and rng.random() < 0.5
                   else float(rng.uniform(2.6, 3.4) if layout != "atrium" else rng.uniform(5, 9)))
        height = ceiling if ceiling is not None else float(rng.uniform(2.5, 4.0))
    walls, bounds = _walls(plan, t, height, rng, np.random.default_rng([seed, 0x717]))
    things = walls + plan.things
    if ceiling is not None:
        x0, y0, x1, y1 = bounds
        things.append(Thing("ceiling", int(Label.PERMANENT), float(rng.uniform(0.5, 0.85)),
                            [Part((x0 + x1) / 2, (y0 + y1) / 2, ceiling, ceiling + 0.1, (x1 - x0) / 2, (y1 - y0) / 2)]))
    world = World(layout, bounds, things, ceiling, float(rng.uniform(0.15, 0.5)), seed, list(plan.free))
    world._cache["keep_clear"] = np.array(plan.keep_clear, float).reshape(-1, 4)
    world._cache["places"] = list(plan.places)  # sogm.simulator.places reads them
    if traffic:
        world._cache["traffic"] = traffic  # sogm.simulator.traffic reads the lanes and parking slots
    return world
