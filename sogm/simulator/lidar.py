"""A lidar rendered by ray casting (open3d RaycastingScene), with a rolling sweep: a spinning one (rings at fixed
elevations), or a non-repetitive solid-state one (preset.pattern "non-repetitive": each column's beams land at other
elevations and the columns at other azimuths in every sweep, as a Livox Mid-360's rosette does, so its returns
form no rings and fill the field of view as sweeps accumulate).

The static scene (ground, permanent, movable: one geometry each, so the geometry id is the class) is
built once per session. Each sweep casts every ray against it from the sensor pose at that ray's own
column time; people are cast per azimuth slice against a small scene of their bodies at the slice's
time. Returns are then perturbed like a real sensor: range noise, random dropouts, and dropouts on
dark or grazing surfaces (a simple received-power model); no-returns are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from sogm.core.classes import Label
from sogm.core.errors import SogmError

# VLP-32C laser elevations (deg), denser near the horizon; ring 0 is the lowest (as the Velodyne driver numbers them).
_VLP32C_ELEVATIONS = [-25.0, -15.64, -11.31, -8.84, -7.25, -6.15, -5.33, -4.67, -4.0, -3.67, -3.33, -3.0,
                      -2.67, -2.33, -2.0, -1.67, -1.33, -1.0, -0.67, -0.33, 0.0, 0.33, 0.67, 1.0, 1.33, 1.67,
                      2.33, 3.33, 4.67, 7.0, 10.33, 15.0]


@dataclass(frozen=True)
class LidarPreset:
    name: str
    elevations_deg: tuple[float, ...]
    columns: int  # azimuth steps per revolution
    rate_hz: float
    min_range: float
    max_range: float
    height: float  # sensor above the ground, m
    range_sigma: float  # m
    dropout: float  # random no-return probability per ray
    slices: int  # azimuth slices in which people are re-posed during a sweep
    pattern: str = "spinning"  # or "non-repetitive": the beams are drawn afresh each sweep (module docstring)
    lasers: int = 0  # non-repetitive: the lasers the ring field numbers (each covers the whole field of view)

    @property
    def rings(self) -> int:
        """Beams per column (a spinning lidar's rings; a non-repetitive one's elevation bands)."""
        return len(self.elevations_deg) - (1 if self.solid_state else 0)

    @property
    def solid_state(self) -> bool:
        return self.pattern == "non-repetitive"

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def meta(self) -> dict:
        """The sensor block of a session's meta.json."""
        if self.solid_state:
            lo, hi = min(self.elevations_deg), max(self.elevations_deg)
            return {"name": self.name, "pattern": self.pattern, "rings": self.lasers, "vfov_deg": [lo, hi],
                    "points_per_sweep": self.columns * self.rings, "rate_hz": self.rate_hz,
                    "min_range": self.min_range, "max_range": self.max_range, "height": self.height,
                    "range_sigma": self.range_sigma,
                    "spin": "clockwise in azimuth, sweep starts behind the sensor (-x); elevations non-repetitive",
                    "points_frame": "sensor frame at each point's own time (not deskewed); time = seconds after "
                                    "stamp; ring = the laser"}
        return {"name": self.name, "rings": self.rings,
                "vfov_deg": [float(min(self.elevations_deg)), float(max(self.elevations_deg))],
                "elevations_deg": [float(e) for e in self.elevations_deg], "columns": self.columns,
                "rate_hz": self.rate_hz, "min_range": self.min_range, "max_range": self.max_range,
                "height": self.height, "azimuth_step_deg": 360.0 / self.columns, "range_sigma": self.range_sigma,
                "spin": "clockwise, sweep starts behind the sensor (-x)",
                "points_frame": "sensor frame at each point's own time (not deskewed); time = seconds after stamp"}


PRESETS = {
    "vlp32": LidarPreset("vlp32", tuple(_VLP32C_ELEVATIONS), 1800, 10.0, 0.1, 30.0, 0.6, 0.015, 0.005, 10),
    # Ouster numbers its beams from the top: ring 0 is +45 deg
    "os0-64": LidarPreset("os0-64", tuple(np.round(np.linspace(45.0, -45.0, 64), 4).tolist()), 1024, 10.0, 0.3, 50.0,
                          0.6, 0.02, 0.005, 8),
    # A sparse sensor: 16 beams 2 deg apart (a VLP-16's), 1.2 deg columns, 4-5k points per sweep indoors
    "sparse16": LidarPreset("sparse16", tuple(float(e) for e in range(-15, 16, 2)), 300, 10.0, 0.3, 30.0, 0.6, 0.02,
                            0.005, 10),
    # A 64-beam lidar on a car's roof (an HDL-64E's two blocks: +2 to -8.33 deg at 1/3 deg, -8.83 to -24.33 at
    # 1/2 deg), 1.7 m up, 2000 columns: 120-128k returns a sweep outdoors
    "hdl64": LidarPreset("hdl64", tuple(sorted(np.round(np.concatenate([np.linspace(2.0, -8.33, 32),
                                                                        np.linspace(-8.83, -24.33, 32)]), 3).tolist())),
                         2000, 10.0, 1.0, 120.0, 1.7, 0.02, 0.005, 10),
    # A non-repetitive solid-state sensor like a Livox Mid-360: 360 x (-7 to 52) deg, 200k points/s (20k a
    # sweep at 10 Hz), 4 lasers; elevations_deg are the edges of its 20 elevation bands (one beam each per column)
    "mid360": LidarPreset("mid360", tuple(np.round(np.linspace(-7.0, 52.0, 21), 4).tolist()), 1000, 10.0, 0.1, 40.0,
                          0.6, 0.02, 0.005, 10, "non-repetitive", 4),
}


def with_rate(preset: LidarPreset, rate_hz: float) -> LidarPreset:
    """The preset spinning at another rate: a spinning lidar fires at a fixed rate, so its columns per revolution
    scale with the period (a VLP-32C gives 3600 columns at 5 Hz, 900 at 20 Hz), and people are re-posed in as many
    slices per second as before. Named NAME@RATEhz (what get_preset reads back)."""
    if not (np.isfinite(rate_hz) and 1.0 <= rate_hz <= 50.0):
        raise SogmError(f"lidar rate must be within 1-50 Hz, got {rate_hz}")
    scale = preset.rate_hz / rate_hz
    return replace(preset, name=f"{preset.name}@{rate_hz:g}hz", rate_hz=float(rate_hz),
                   columns=int(round(preset.columns * scale)), slices=max(4, int(round(preset.slices * scale))))


def get_preset(name: str) -> LidarPreset:
    """A preset by name; NAME@RATEhz is that preset at another rate (with_rate)."""
    base, _, rate = name.partition("@")
    if base not in PRESETS or (rate and not rate.endswith("hz")):
        raise SogmError(f"unknown lidar preset {name!r} (choose from {', '.join(PRESETS)}, or NAME@RATEhz)")
    if not rate:
        return PRESETS[base]
    try:
        hz = float(rate[:-2])
    except ValueError:
        raise SogmError(f"unknown lidar preset {name!r}: the rate after @ is not a number") from None
    return with_rate(PRESETS[base], hz)


BAND = 200.0  # m between the copies of the people of successive slices (> any sensor's range)


@dataclass
class PeopleBatch:
    """People posed at every slice's time, in one mesh: slice k's bodies are lifted by k * BAND in z."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (F, 3) uint32
    owner: np.ndarray  # (F,) person index of each triangle
    reflectivity: np.ndarray  # (P,) per person
    columns: np.ndarray  # (M,) columns where a ray may hit someone (others are not cast)
    min_dist: np.ndarray | None = None  # (M,) horizontal distance to the nearest body centre in that column


@dataclass
class Sweep:
    """One rendered sweep, column-major (time order). N returns."""

    points: np.ndarray  # (N, 3) float32, sensor frame at each point's time
    time: np.ndarray  # (N,) float32 in [0, period)
    ring: np.ndarray  # (N,) uint16
    intensity: np.ndarray  # (N,) float32 0..255
    labels: np.ndarray  # (N,) uint8 Label
    instance: np.ndarray  # (N,) int32: person index for dynamic points, thing index for static, -1 ground


class Lidar:
    """Renders sweeps of one session's static world plus moving people."""

    def __init__(self, preset: LidarPreset, world):
        self.preset = preset
        self.last_poses: np.ndarray | None = None  # (C, 4, 4) column poses of the last sweep
        el = np.deg2rad(np.asarray(preset.elevations_deg))
        if preset.solid_state:  # band centres until the first sweep draws its pattern
            el = (el[1:] + el[:-1]) / 2
        # clockwise spin starting behind the sensor
        az = np.pi - 2 * np.pi * np.arange(preset.columns) / preset.columns
        self.col_time = (np.arange(preset.columns) / preset.columns * preset.period)  # (C,)
        self._set_beams(az, el[None, :])
        self.slice_bounds = np.linspace(0, preset.columns, preset.slices + 1).astype(int)
        self.column_slice = np.searchsorted(self.slice_bounds, np.arange(preset.columns), side="right") - 1
        self.scene = o3d.t.geometry.RaycastingScene()
        self.gid_label = {}
        self.tri_thing: dict[int, np.ndarray] = {}
        self.thing_refl = np.array([t.reflectivity for t in world.things] + [world.floor_reflectivity], np.float32)
        self.thing_transmit = np.array([t.transmit for t in world.things] + [0.0], np.float32)
        for label, (v, f, owner) in world.meshes_by_label().items():
            if len(f) == 0:
                continue
            gid = self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
            self.gid_label[gid] = label
            # ground owner -1 indexes the floor reflectivity (last entry)
            self.tri_thing[gid] = owner.astype(np.int64)
        n = max(self.gid_label) + 2
        self._label_lut = np.zeros(n, np.uint8)
        for gid, lab in self.gid_label.items():
            self._label_lut[gid] = lab
        self._owner_offset = np.zeros(n, np.int64)
        self._owners = np.concatenate([self.tri_thing[g] for g in sorted(self.tri_thing)])
        off = 0
        for g in sorted(self.tri_thing):
            self._owner_offset[g] = off
            off += len(self.tri_thing[g])

    def _set_beams(self, az: np.ndarray, el: np.ndarray) -> None:
        """Column azimuths (C,) and beam elevations, (1, R) for fixed rings or (C, R): the (C, R, 3) unit
        directions in the sensor frame."""
        self.azimuth = az
        ce, se = np.cos(el), np.sin(el)
        self.cos_el, self.sin_el = ce.astype(np.float32), se.astype(np.float32)
        shape = (len(az), el.shape[1])
        self.dirs = np.stack([ce * np.cos(az)[:, None], ce * np.sin(az)[:, None], np.broadcast_to(se, shape)],
                             -1).astype(np.float32)

    def _draw_pattern(self, rng: np.random.Generator) -> None:
        """A non-repetitive sweep's beams: the columns shifted by a random fraction of a column, and each column's
        beam in elevation band j at a random elevation within it (drawn from the lidar's generator, so a restored
        simulation snapshot renders the same sweeps)."""
        p = self.preset
        edges = np.deg2rad(np.asarray(p.elevations_deg))
        C, R = p.columns, p.rings
        shift = rng.random()
        az = np.pi - 2 * np.pi * (np.arange(C) + shift) / C
        el = edges[None, :-1] + rng.random((C, R)) * np.diff(edges)[None]
        self._set_beams(az, el)

    def column_of_azimuth(self, az: np.ndarray) -> np.ndarray:
        """Fractional column index of sensor-frame azimuths (rad)."""
        C = self.preset.columns
        return ((np.pi - az) * C / (2 * np.pi)) % C

    def sweep(self, poses: np.ndarray, people: "PeopleBatch | None", rng: np.random.Generator,
              cars: "PeopleBatch | None" = None) -> Sweep:
        """Render one sweep.

        poses (C, 4, 4): T_world_sensor at each column's time (self.col_time after the stamp).
        people: the bodies of every slice in one mesh (see PeopleBatch), or None; cars: moving cars the same way.
        """
        self.last_poses = poses  # for writers that deskew the sweep (sogm.simulator.simulate)
        if self.preset.solid_state:
            self._draw_pattern(rng)
        rays = self._rays(poses)
        hits = self._cast(rays)
        self._through_glass(rays, hits, rng)
        for movers in (people, cars):
            if movers is not None and len(movers.columns):
                self._hit_people(rays, hits, movers)
        return self._sensor_effects(rays, hits, rng)

    def _rays(self, poses: np.ndarray) -> np.ndarray:
        """(C * R, 6) world ray origins and directions of every column and ring."""
        C, R = self.preset.columns, self.preset.rings
        rays = np.empty((C, R, 6), np.float32)
        rays[..., :3] = poses[:, None, :3, 3]
        rot = poses[:, :3, :3]
        if np.all(rot[:, 2, :2] == 0.0) and np.all(rot[:, :2, 2] == 0.0):  # yaw only: rotate the azimuths
            world_az = self.azimuth + np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
            rays[..., 3] = np.cos(world_az)[:, None] * self.cos_el
            rays[..., 4] = np.sin(world_az)[:, None] * self.cos_el
            rays[..., 5] = self.sin_el
        else:
            rot32 = rot.astype(np.float32)
            for i in range(3):
                out = rays[..., 3 + i]
                np.multiply(self.dirs[..., 0], rot32[:, None, i, 0], out=out)
                out += self.dirs[..., 1] * rot32[:, None, i, 1]
                out += self.dirs[..., 2] * rot32[:, None, i, 2]
        return rays.reshape(-1, 6)

    def _cast(self, rays: np.ndarray) -> dict:
        """Per-ray results over all C * R rays (range, hit, normal, label, thing, reflectivity); no-hits (inf) and
        hits beyond max_range are dropped by _sensor_effects."""
        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        r_all = hit["t_hit"].numpy().copy()
        hit_any = r_all <= self.preset.max_range
        gid = np.where(hit_any, hit["geometry_ids"].numpy(), 0).astype(np.int64)
        prim = np.where(hit_any, hit["primitive_ids"].numpy(), 0).astype(np.int64)
        thing = self._owners[self._owner_offset[gid] + prim]
        return {"r": r_all, "hit": hit_any, "normal": hit["primitive_normals"].numpy().copy(),
                "label": self._label_lut[gid], "thing": thing,
                "refl": self.thing_refl[thing]}  # thing -1 (ground) -> the floor's reflectivity

    def _through_glass(self, rays: np.ndarray, hits: dict, rng: np.random.Generator) -> None:
        """Glass: most rays pass through and return from what lies behind; the rest return from the pane (and
        only near normal incidence, see _sensor_effects)."""
        r_all, hit_any, thing_all = hits["r"], hits["hit"], hits["thing"]
        glass = np.flatnonzero(hit_any & (self.thing_transmit[thing_all] > 0))
        if not len(glass):
            return
        through = glass[rng.random(len(glass), dtype=np.float32) < self.thing_transmit[thing_all[glass]]]
        for _ in range(4):  # in, out of the pane, and maybe a second pane
            if len(through) == 0:
                break
            start = r_all[through] + 1e-3
            re = rays[through].copy()
            re[:, :3] += re[:, 3:] * start[:, None]
            h2 = self.scene.cast_rays(o3d.core.Tensor.from_numpy(re))
            t2 = h2["t_hit"].numpy() + start
            ok = t2 <= self.preset.max_range
            g2 = np.where(ok, h2["geometry_ids"].numpy(), 0).astype(np.int64)
            p2 = np.where(ok, h2["primitive_ids"].numpy(), 0).astype(np.int64)
            th2 = self._owners[self._owner_offset[g2] + p2]
            pane = thing_all[through]
            r_all[through] = np.where(ok, t2, np.inf)
            hit_any[through] = ok
            hits["normal"][through] = h2["primitive_normals"].numpy()
            hits["label"][through], thing_all[through] = self._label_lut[g2], th2
            hits["refl"][through] = self.thing_refl[th2]
            through = through[ok & (th2 == pane)]  # at the far side of the same pane: go on through

    def _hit_people(self, rays: np.ndarray, hits: dict, people: "PeopleBatch") -> None:
        """One scene holds every slice's bodies, slice k lifted by k * BAND; each ray is lifted with its slice, so
        it can only meet the bodies of its own time within the sensor's range."""
        R = self.preset.rings
        r_all, hit_any = hits["r"], hits["hit"]
        ids = (people.columns[:, None] * R + np.arange(R)[None]).ravel()
        lift = BAND * self.column_slice[people.columns].repeat(R)
        if people.min_dist is not None:  # a ray stopped by a wall or the floor well before anyone: skip
            reach = np.repeat(people.min_dist - 0.6, R)
            near = ~hit_any[ids] | (r_all[ids] >= reach)
            ids, lift = ids[near], lift[near]
        sub = rays[ids].copy()
        sub[:, 2] += lift
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor.from_numpy(people.vertices), o3d.core.Tensor.from_numpy(people.triangles))
        ph = sc.cast_rays(o3d.core.Tensor.from_numpy(sub))
        pt = ph["t_hit"].numpy()
        closer = np.flatnonzero(pt < np.where(hit_any[ids], r_all[ids], self.preset.max_range))
        if len(closer):
            ids = ids[closer]
            pid = people.owner[ph["primitive_ids"].numpy()[closer].astype(np.int64)]
            r_all[ids], hits["normal"][ids] = pt[closer], ph["primitive_normals"].numpy()[closer]
            hits["label"][ids], hits["refl"][ids] = int(Label.DYNAMIC), people.reflectivity[pid]
            hits["thing"][ids] = pid
            hit_any[ids] = True

    def _sensor_effects(self, rays: np.ndarray, hits: dict, rng: np.random.Generator) -> Sweep:
        """Range noise, returns lost by received power and dropout, and intensity, for the rays that hit."""
        p, R = self.preset, self.preset.rings
        valid = np.flatnonzero(hits["hit"])
        r, normal, labels = hits["r"][valid], hits["normal"][valid], hits["label"][valid]
        refl, thing = hits["refl"][valid], hits["thing"][valid]
        n = len(valid)
        u = rng.random(n, dtype=np.float32)
        noise = rng.standard_normal(n, dtype=np.float32) * np.float32(p.range_sigma)
        d = rays[valid, 3:]
        cos_inc = np.abs(normal[:, 0] * d[:, 0] + normal[:, 1] * d[:, 1] + normal[:, 2] * d[:, 2])
        # received power ~ reflectivity * cos(incidence) / range^2 against a detection floor
        power = refl * cos_inc / np.maximum(r / 10.0, 0.3) ** 2
        p_return = np.clip(power / 0.012, 0.0, 1.0) * (1.0 - p.dropout)
        # glass returns only head-on (a person's `thing` is its person index, not a world thing)
        specular = labels != Label.DYNAMIC
        specular[specular] = self.thing_transmit[thing[specular]] > 0
        p_return[specular] *= cos_inc[specular] ** 8
        keep = (r >= p.min_range) & (u < p_return)
        rn = r[keep] + noise[keep]
        idx = valid[keep]
        pts = self.dirs.reshape(-1, 3)[idx] * rn[:, None]
        inten = 255.0 * refl[keep] * (0.3 + 0.7 * cos_inc[keep]) + 2.0 * rng.standard_normal(len(idx), dtype=np.float32)
        inten = np.clip(inten, 0, 255)
        col, ring = np.divmod(idx, R)
        if p.solid_state:  # the ring field numbers the lasers, which take the bands in turn
            ring = (ring + col) % p.lasers
        return Sweep(pts, self.col_time[col].astype(np.float32), ring.astype(np.uint16),
                     np.round(inten).astype(np.float32), labels[keep].astype(np.uint8), thing[keep].astype(np.int32))
