"""Free space per frame by a polar range image (one row per lidar ring, one column per azimuth bin).

For one frame, each bin keeps the minimum range of its returns, then the minimum over its two azimuth
neighbours (a beam is wider than its bin; this stops rays from clearing thin or edge structure).
A query point of the session (a voxel centroid) that falls in a bin is
    free      if its range r < R_bin - margin(R_bin)   (the beam passed through it)
    occupied  if |r - R_bin| <= margin(R_bin)           (the beam stopped at it)
    unknown   otherwise (occluded, out of the field of view, or no return in that bin),
with margin(R) = margin_abs + R * margin_bins * bin_width (range noise, beam width, pose error).
Surfaces seen at grazing incidence are never cleared. Everything is vectorised over points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_LUT_PER_RAD = 180.0 / np.pi / 0.005
_LUT_SIZE = int(np.pi * _LUT_PER_RAD) + 1


@dataclass(frozen=True)
class SensorModel:
    """Binning of a spinning lidar: ring elevation edges (R+1,) ascending, the rings' beam elevations
    (R,) (radians), and the number of azimuth bins."""

    ring_edges: np.ndarray
    ring_centres: np.ndarray
    n_azimuth: int

    @property
    def n_rings(self) -> int:
        return len(self.ring_edges) - 1

    @property
    def azimuth_step(self) -> float:
        return 2 * np.pi / self.n_azimuth

    def to_dict(self) -> dict:
        """What the report records of the inferred sensor model."""
        return {"ring_elevations_deg": np.degrees(self.ring_centres).round(3).tolist(), "n_rings": self.n_rings,
                "n_azimuth": self.n_azimuth, "azimuth_step_deg": round(float(np.degrees(self.azimuth_step)), 4)}

    def bins(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sensor-frame (N, 3) -> (range (N,), flat bin index (N,) (-1 outside the vertical field of view),
        angle (N,) between the point's elevation and its ring's beam elevation). float32 inside: speed."""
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
    return centres


def estimate_sensor(frames: list[np.ndarray], rings: list[np.ndarray | None], max_azimuth: int = 3600,
                    min_range: float = 0.4) -> SensorModel:
    """Fit the binning to a few sensor-frame frames (N_i, 3), using the ring field where it holds rings.

    Without rings (or with a ring field whose rings overlap in elevation), elevations are clustered; when they
    do not form rings (solid-state sensors), uniform 0.5 deg elevation bins are used. Points nearer than
    min_range (m) are left out.
    """
    pts = np.concatenate(frames)
    # Returns off the robot itself (or no-returns written as zeros) have no meaningful elevation.
    far = np.linalg.norm(pts, axis=1) > min_range
    if not far.any():
        far[:] = True
    rho = np.hypot(pts[far, 0], pts[far, 1])
    el = np.arctan2(pts[far, 2], rho)
    centres = None
    if all(r is not None for r in rings):
        centres = _elevation_centres_from_rings(el, np.concatenate(rings)[far])
    if centres is None:
        centres = _elevation_centres_from_gaps(el)
    if centres is None or len(centres) < 2:
        step = np.radians(0.5)
        edges = np.arange(el.min() - step / 2, el.max() + step, step)
        centres = (edges[1:] + edges[:-1]) / 2
        n_rows = len(edges) - 1
    else:
        mid = (centres[1:] + centres[:-1]) / 2
        first, last = centres[0] - (mid[0] - centres[0]), centres[-1] + (centres[-1] - mid[-1])
        edges = np.concatenate([[first], mid, [last]])
        n_rows = len(centres)
    # Azimuth columns: points per ring and frame (a spinning lidar fires the same number per ring).
    per_row = len(pts) / max(len(frames), 1) / n_rows
    n_az = int(np.clip(round(per_row), 90, max_azimuth))
    return SensorModel(edges.astype(np.float64), np.asarray(centres, np.float64), n_az)


DILATIONS = (1, 2, 4, 8, 16, 32)  # azimuth half-widths (bins) of the stacked range images


def range_image(sensor: SensorModel, pts: np.ndarray, min_range: float) -> np.ndarray:
    """Sensor-frame returns (N, 3) -> (D, R, A) float32: the minimum range per bin, then its minimum over
    +-k azimuth bins for every k in DILATIONS (a query takes the one that spans its voxel at its range);
    inf where no return (no information there)."""
    r, b, _ = sensor.bins(pts)
    ok = (b >= 0) & (r >= min_range)
    img = np.full(sensor.n_rings * sensor.n_azimuth, np.inf, np.float32)
    np.minimum.at(img, b[ok], r[ok].astype(np.float32))
    img = img.reshape(sensor.n_rings, sensor.n_azimuth)
    out, cur, width = [], img, 0
    for k in DILATIONS:  # grow the window by doubling: min over +-k from two shifted +-(k/2) windows
        while width < k:
            step = max(width, 1)
            cur = np.minimum(cur, np.minimum(np.roll(cur, step, 1), np.roll(cur, -step, 1)))
            width += step
        out.append(cur)
    return np.stack(out)


def trace(sensor: SensorModel, image: np.ndarray, queries: np.ndarray, normals: np.ndarray | None,
          margin_abs: float, margin_bins: float, grazing_cos: float, beam_reach: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Observe sensor-frame query points (M, 3) with unit normals (M, 3) in one frame's range image.

    A query may sit off its bin's beam by up to `lateral` = beam_reach + r * margin_bins * bin width
    (half a voxel plus the beam's width); queries farther from the ring's beam cone are not observed
    (between widely spaced rings nothing passed). On a surface seen at incidence theta that offset is a
    range difference of lateral * tan(theta), so the margin grows with it; surfaces beyond `grazing_cos`
    are never cleared. Returns (free (M,) bool, occupied (M,) bool)."""
    r, b, off = sensor.bins(queries)
    lateral = beam_reach + r * (margin_bins * sensor.azimuth_step)
    inside = (b >= 0) & (r * np.sin(off) <= lateral)
    # Azimuth window that spans +-beam_reach around the query at its range.
    need = np.ceil(beam_reach / np.maximum(r * sensor.azimuth_step, 1e-6))
    level = np.minimum(np.searchsorted(np.asarray(DILATIONS), need), len(DILATIONS) - 1)
    plane = image.shape[1] * image.shape[2]
    big = image.reshape(-1)[level * plane + np.where(inside, b, 0)]
    known = inside & np.isfinite(big)
    big = np.where(known, big, 0.0)
    if normals is not None:  # rows of nan: a point in empty space (no surface, no grazing)
        has = np.isfinite(normals[:, 0])
        cos_inc = np.abs(np.einsum("ij,ij->i", np.where(has[:, None], normals, 0.0), queries))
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
