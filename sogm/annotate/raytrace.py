"""Free space per frame by a polar range image: one row per lidar ring (or per step of a fine elevation grid),
one column per azimuth bin.

For one frame, each bin keeps the minimum range of its returns, then the minimum over its azimuth neighbours
(a beam is wider than its bin; this stops rays from clearing thin or edge structure).
A query point of the session (a voxel centroid) that falls in a bin is
    free      if its range r < R_bin - margin(R_bin)   (the beam passed through it)
    occupied  if |r - R_bin| <= margin(R_bin)           (the beam stopped at it)
    unknown   otherwise (occluded, out of the field of view, or no return in that bin),
with margin(R) = margin_abs + R * margin_bins * bin_width (range noise, beam width, pose error).
Surfaces seen at grazing incidence are never cleared. Everything is vectorised over points.

The binning comes from the returns themselves (estimate_sensor), never from how many there are: a sweep may be
cropped, have its ground removed upstream or lose most returns to open space.
- rows: the ring field where it holds rings of a spinning lidar, else the elevations' clusters; where the
  elevations form no rings (a solid-state or non-repetitive pattern, rings blurred by deskewing, a cloud given in a
  tilted frame), a uniform elevation grid, looked up with a window over neighbouring rows as wide as the query's
  footprint: the model then makes no assumption about where the beams point (`rows == "grid"`);
- the azimuth step: the median spacing of neighbouring returns within a ring (a spinning lidar's column step), or on
  the grid the returns' median nearest-neighbour angular spacing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

_LUT_PER_RAD = 180.0 / np.pi / 0.005
_LUT_SIZE = int(np.pi * _LUT_PER_RAD) + 1
MAX_GRID_CELLS = 400_000  # rows x columns of an elevation grid (speed: the image is rebuilt for every frame)


@dataclass(frozen=True)
class SensorModel:
    """Binning of the range image: row elevation edges (R+1,) ascending, the rows' elevations (R,) (radians), the
    number of azimuth bins, and what the rows are: "rings" (one per beam; a query must lie on its ring's cone) or
    "grid" (a uniform elevation grid, looked up over as many rows as the query's footprint spans). `fit` records
    how the model was found (report.json's sensor block)."""

    ring_edges: np.ndarray
    ring_centres: np.ndarray
    n_azimuth: int
    rows: str = "rings"
    fit: dict = field(default_factory=dict, compare=False)

    @property
    def n_rings(self) -> int:
        return len(self.ring_edges) - 1

    @property
    def azimuth_step(self) -> float:
        return 2 * np.pi / self.n_azimuth

    @property
    def grid(self) -> bool:
        return self.rows == "grid"

    @property
    def row_step(self) -> float:
        """Mean elevation step between rows (rad)."""
        return float(self.ring_edges[-1] - self.ring_edges[0]) / max(self.n_rings, 1)

    def to_dict(self) -> dict:
        """What the report records of the inferred sensor model."""
        d = {"rows": self.rows, "n_rings": self.n_rings, "n_azimuth": self.n_azimuth,
             "azimuth_step_deg": round(float(np.degrees(self.azimuth_step)), 4)}
        if self.grid:
            d["row_step_deg"] = round(float(np.degrees(self.row_step)), 4)
            d["vfov_deg"] = np.degrees(self.ring_edges[[0, -1]]).round(3).tolist()
        else:
            d["ring_elevations_deg"] = np.degrees(self.ring_centres).round(3).tolist()
        return {**d, **self.fit}

    def bins(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sensor-frame (N, 3) -> (range (N,), flat bin index (N,) (-1 outside the vertical field of view),
        angle (N,) between the point's elevation and its row's elevation). float32 inside: speed."""
        pts = np.asarray(pts, np.float32)
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        rho = np.hypot(x, y)
        r = np.sqrt(rho * rho + z * z)
        el = np.arctan2(z, rho)
        ring = self._ring_lut()[np.clip(((el + np.pi / 2) * _LUT_PER_RAD).astype(np.int64), 0, _LUT_SIZE - 1)]
        az = ((np.arctan2(y, x) + np.float32(np.pi)) * np.float32(1.0 / self.azimuth_step)).astype(np.int64)
        az = np.minimum(az, self.n_azimuth - 1)
        ok = ring >= 0
        ring = np.maximum(ring, 0)
        return r, np.where(ok, ring * self.n_azimuth + az, -1), np.abs(el - self._centres32()[ring])

    def _ring_lut(self) -> np.ndarray:
        """Ring index (-1 outside the field of view) for elevations quantised at 0.005 deg."""
        lut = self.__dict__.get("_lut")
        if lut is None:
            el = (np.arange(_LUT_SIZE) + 0.5) / _LUT_PER_RAD - np.pi / 2
            lut = np.searchsorted(self.ring_edges, el) - 1
            lut[(lut < 0) | (lut >= self.n_rings)] = -1
            object.__setattr__(self, "_lut", lut)
        return lut

    def _centres32(self) -> np.ndarray:
        c = self.__dict__.get("_c32")
        if c is None:
            c = self.ring_centres.astype(np.float32)
            object.__setattr__(self, "_c32", c)
        return c


def _elevation_centres_from_rings(el: np.ndarray, ring: np.ndarray) -> np.ndarray | None:
    """Each ring's median elevation; None when the field does not hold rings of a spinning lidar, i.e. when
    the rings' elevations overlap (Livox writes its `line`, each laser sweeping the whole field of view)."""
    ids, inv = np.unique(ring, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    splits = np.cumsum(np.bincount(inv))[:-1]
    groups = np.split(el[order], splits)
    centres = np.array([np.median(g) for g in groups])
    spread = np.median([np.subtract(*np.percentile(g, [90, 10])) for g in groups])
    gaps = np.diff(np.sort(centres))
    if len(gaps) and (gaps.min() <= 0 or spread > np.median(gaps)):
        return None
    return np.sort(centres)


def _elevation_centres_from_gaps(el: np.ndarray, resolution: float = np.radians(0.05)) -> np.ndarray | None:
    """Rings as clusters of elevation angles separated by empty histogram bins; None if not ring-like."""
    lo, hi = el.min(), el.max()
    nb = int((hi - lo) / resolution) + 3
    hist = np.bincount(((el - lo) / resolution).astype(np.int64) + 1, minlength=nb)
    occ = hist > max(1, 0.02 * hist.max())
    edges = np.flatnonzero(np.diff(occ.astype(np.int8)))  # run starts/ends
    starts, ends = edges[::2] + 1, edges[1::2] + 1
    if len(starts) < 4 or len(starts) > 512:
        return None
    centres = [np.average(np.arange(s, e), weights=hist[s:e]) for s, e in zip(starts, ends)]
    centres = lo + (np.array(centres) - 1 + 0.5) * resolution
    gaps = np.diff(centres)
    if gaps.min() < 0.25 * np.median(gaps):
        return None  # irregular: not a set of discrete rings
    if (ends - starts).max() * resolution > 2 * np.median(gaps):
        return None  # a wide band with a few stray bins beside it (a solid-state pattern), not thin rings
    return centres


def azimuth_spacing_in_rings(az: np.ndarray, group: np.ndarray) -> float | None:
    """A spinning lidar's column step (rad) from its returns: the spacing of azimuth neighbours within each group
    (one ring of one sweep), the median of the spacings near the smallest common one, so that returns lost (open
    space, dark surfaces, a crop) do not count. None with too few neighbours."""
    order = np.lexsort((az, group))
    d = np.diff(az[order])
    d = d[(np.diff(group[order]) == 0) & (d > 1e-5)]
    if len(d) < 20:
        return None
    low = np.percentile(d, 25)
    return float(np.median(d[d <= 1.5 * low]))


def angular_spacing(frames: list[np.ndarray], per_frame: int = 4000, seed: int = 0) -> float | None:
    """The returns' median nearest-neighbour angular spacing (rad) within a sweep, over a sample of each sweep's
    returns (unit directions; chord = angle at these scales). None without enough returns."""
    rng = np.random.default_rng(seed)
    found = []
    for p in frames:
        if len(p) < 20:
            continue
        u = p / np.linalg.norm(p, axis=1, keepdims=True)
        pick = rng.choice(len(u), min(per_frame, len(u)), replace=False)
        dist, _ = cKDTree(u).query(u[pick], k=2)
        d = dist[:, 1]
        found.append(d[d > 1e-6])
    d = np.concatenate(found) if found else np.zeros(0)
    return float(np.median(d)) if len(d) >= 20 else None


def _grid_rows(el: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    edges = np.arange(el.min() - step / 2, el.max() + step, step)
    return edges, (edges[1:] + edges[:-1]) / 2


def estimate_sensor(frames: list[np.ndarray], rings: list[np.ndarray | None], max_azimuth: int = 7200,
                    min_range: float = 0.4) -> SensorModel:
    """Fit the binning to a few sensor-frame frames (N_i, 3), using the ring field where it holds rings.

    Without rings (or with a ring field whose rings overlap in elevation), elevations are clustered into rings, and
    the azimuth step is the spacing of neighbouring returns within a ring. When the elevations do not form rings,
    the rows are a uniform elevation grid, rows and columns at the returns' nearest-neighbour angular spacing.
    Points nearer than min_range (m) are left out.
    """
    far = [np.linalg.norm(p, axis=1) > min_range for p in frames]
    if not any(f.any() for f in far):
        far = [np.ones(len(p), bool) for p in frames]
    kept = [p[f] for p, f in zip(frames, far)]
    pts = np.concatenate(kept)
    fid = np.concatenate([np.full(len(p), k) for k, p in enumerate(kept)])
    el = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    az = np.arctan2(pts[:, 1], pts[:, 0])
    centres, rows_from, ring_ids = None, None, None
    if all(r is not None for r in rings):
        ring_ids = np.concatenate([r[f] for r, f in zip(rings, far)]).astype(np.int64)
        centres, rows_from = _elevation_centres_from_rings(el, ring_ids), "ring field"
    if centres is None:
        centres, rows_from, ring_ids = _elevation_centres_from_gaps(el), "elevation clusters", None
    if centres is not None and len(centres) >= 2:
        mid = (centres[1:] + centres[:-1]) / 2
        first, last = centres[0] - (mid[0] - centres[0]), centres[-1] + (centres[-1] - mid[-1])
        edges = np.concatenate([[first], mid, [last]])
        row = ring_ids if ring_ids is not None else np.clip(np.searchsorted(edges, el) - 1, 0, len(centres) - 1)
        two = fid < 2  # two sweeps are plenty of neighbours
        step = azimuth_spacing_in_rings(az[two], fid[two] * (int(row.max()) + 1) + row[two])
        fit = {"rows_from": rows_from, "azimuth_from": "spacing of neighbouring returns within a ring"}
        if step is None:  # too few returns per ring: the points per ring and frame
            step = 2 * np.pi * len(centres) * max(len(frames), 1) / max(len(pts), 1)
            fit["azimuth_from"] = "returns per ring (too few neighbours)"
        fit["angular_spacing_deg"] = round(float(np.degrees(step)), 4)
        n_az = int(np.clip(round(2 * np.pi / step), 90, max_azimuth))
        return SensorModel(edges.astype(np.float64), np.asarray(centres, np.float64), n_az, "rings", fit)
    return _grid_model(kept, el, max_azimuth)


def _grid_model(frames: list[np.ndarray], el: np.ndarray, max_azimuth: int) -> SensorModel:
    """Elevations that form no rings: a uniform grid at the returns' angular spacing (coarsened to MAX_GRID_CELLS)."""
    spacing = angular_spacing(frames)
    fit = {"rows_from": "returns' angular spacing (no rings)",
           "azimuth_from": "nearest-neighbour angular spacing of returns"}
    if spacing is None:
        spacing = np.radians(0.5)
        fit["azimuth_from"] = "0.5 deg (too few returns)"
    fit["angular_spacing_deg"] = round(float(np.degrees(spacing)), 4)
    step = float(np.clip(spacing, 2 * np.pi / max_azimuth, np.radians(4.0)))
    span = float(el.max() - el.min()) + step
    cells = (span / step) * (2 * np.pi / step)
    if cells > MAX_GRID_CELLS:
        step *= np.sqrt(cells / MAX_GRID_CELLS)
    edges, centres = _grid_rows(el, step)
    n_az = int(np.clip(round(2 * np.pi / step), 90, max_azimuth))
    return SensorModel(edges.astype(np.float64), centres.astype(np.float64), n_az, "grid", fit)


DILATIONS = (1, 2, 4, 8, 16, 32)  # azimuth half-widths (bins) of the stacked range images


def _min_shift_rows(a: np.ndarray, s: int) -> np.ndarray:
    """min(a, a shifted up by s rows, a shifted down by s rows); rows do not wrap around."""
    out = a.copy()
    np.minimum(out[s:], a[:-s], out=out[s:])
    np.minimum(out[:-s], a[s:], out=out[:-s])
    return out


def range_image(sensor: SensorModel, pts: np.ndarray, min_range: float) -> np.ndarray:
    """Sensor-frame returns (N, 3) -> (D, R, A) float32: the minimum range per bin, then its minimum over
    +-k azimuth bins for every k in DILATIONS (a query takes the one that spans its voxel at its range);
    inf where no return (no information there). On an elevation grid, level k is also the minimum over the rows
    within the same angle (+-k azimuth steps), since the beams do not follow the rows."""
    r, b, _ = sensor.bins(pts)
    ok = (b >= 0) & (r >= min_range)
    img = np.full(sensor.n_rings * sensor.n_azimuth, np.inf, np.float32)
    np.minimum.at(img, b[ok], r[ok].astype(np.float32))
    img = img.reshape(sensor.n_rings, sensor.n_azimuth)
    ratio = sensor.azimuth_step / sensor.row_step if sensor.grid else 0.0
    out, cur, width, rows = [], img, 0, 0
    for k in DILATIONS:  # grow the window by doubling: min over +-k from two shifted +-(k/2) windows
        while width < k:
            step = max(width, 1)
            cur = np.minimum(cur, np.minimum(np.roll(cur, step, 1), np.roll(cur, -step, 1)))
            width += step
        want = min(int(np.ceil(k * ratio - 1e-6)), sensor.n_rings - 1)
        while rows < want:
            step = min(max(rows, 1), want - rows)
            cur = _min_shift_rows(cur, step)
            rows += step
        out.append(cur)
    return np.stack(out)


def trace(sensor: SensorModel, image: np.ndarray, queries: np.ndarray, normals: np.ndarray | None,
          margin_abs: float, margin_bins: float, grazing_cos: float, beam_reach: float,
          normal_dot: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Observe sensor-frame query points (M, 3) with unit normals (M, 3) in one frame's range image.

    A query may sit off its bin's beam by up to `lateral` = beam_reach + r * margin_bins * bin width
    (half a voxel plus the beam's width); queries farther from the ring's beam cone are not observed
    (between widely spaced rings nothing passed). On an elevation grid the window's rows play that part: a
    query with no return within its footprint is not observed. On a surface seen at incidence theta that offset is a
    range difference of lateral * tan(theta), so the margin grows with it; surfaces beyond `grazing_cos`
    are never cleared. normal_dot (M,): the normals' dot products with the queries, where the caller has them in
    another frame (a dot product does not depend on it); normals are then not read. Returns (free (M,) bool,
    occupied (M,) bool)."""
    r, b, off = sensor.bins(queries)
    lateral = beam_reach + r * (margin_bins * sensor.azimuth_step)
    inside = (b >= 0) if sensor.grid else (b >= 0) & (r * np.sin(off) <= lateral)
    # Azimuth window that spans +-beam_reach around the query at its range.
    need = np.ceil(beam_reach / np.maximum(r * sensor.azimuth_step, 1e-6))
    level = np.minimum(np.searchsorted(np.asarray(DILATIONS), need), len(DILATIONS) - 1)
    plane = image.shape[1] * image.shape[2]
    big = image.reshape(-1)[level * plane + np.where(inside, b, 0)]
    known = inside & np.isfinite(big)
    big = np.where(known, big, 0.0)
    if normal_dot is None and normals is not None:
        normal_dot = np.einsum("ij,ij->i", normals, queries)
    if normal_dot is not None:  # nan: a point in empty space (no surface, no grazing)
        has = np.isfinite(normal_dot)
        cos_inc = np.abs(np.where(has, normal_dot, 0.0))
        cos_inc = np.where(has, np.clip(cos_inc / np.maximum(r, 1e-6), 1e-3, 1.0), 1.0)
        tan_inc = np.sqrt(1.0 - cos_inc ** 2) / cos_inc
        margin = margin_abs + lateral * np.maximum(tan_inc, 1.0)
        clear_ok = cos_inc >= grazing_cos
    else:
        margin = margin_abs + lateral
        clear_ok = True
    free = known & (r < big - margin) & clear_ok
    occ = known & (np.abs(r - big) <= margin)
    return free, occ
