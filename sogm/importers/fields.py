"""Map the named point fields of any source (PLY, PCD, KITTI, PointCloud2) onto a log Frame.

Every importer reads a file or message into {field name: (N,) array} and hands it here, so the
field conventions live in one place:
    x, y, z                         required, metres in the sensor frame
    time | t | timestamp | ...      per-point time; relative or absolute -> seconds since the frame stamp
    ring | channel | laser_id       laser index -> uint16
    intensity | reflectivity | ...  -> float32
    range                           only marks no-return (0 or non-finite); not kept
Points without a return are dropped and counted: a non-finite value in any kept field (organised clouds mark
no-return with NaN), a point at the sensor's origin (Ouster drivers write no-return as 0, 0, 0) or a range of 0
(Ouster's `range`, range images). Other fields are ignored here; `Converted.keep` says which points were kept,
for a source that keeps some of them beside the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sogm.core.errors import SogmError
from sogm.data.log import Frame

TIME_NAMES = ("time", "t", "timestamp", "time_stamp", "offset_time")
RING_NAMES = ("ring", "channel", "laser_id", "line")
INTENSITY_NAMES = ("intensity", "reflectivity", "i", "remission")
RANGE_NAMES = ("range",)
FRAME_FIELD_NAMES = ("x", "y", "z") + TIME_NAMES + RING_NAMES + INTENSITY_NAMES + RANGE_NAMES

# A float time field whose values exceed this is absolute (seconds since the epoch), not relative.
_ABSOLUTE_SECONDS = 1e5
# An integer time field is in nanoseconds; above this it is absolute (ns since the epoch).
_ABSOLUTE_NS = 1e15
# Nearer than this (m) is no measurement: no lidar ranges below a few centimetres.
_NO_RETURN_RANGE = 1e-3
# Per-point times of one sweep span less than this (s) and lie within it of the frame stamp (5-20 Hz lidars).
_MAX_SWEEP_S = 1.0


@dataclass
class Converted:
    """A frame built from raw fields, or None when no point with a return was left."""

    frame: Frame | None
    n_in: int  # points in the source
    n_dropped: int  # points without a return removed (non-finite, or at the origin)
    notes: tuple[str, ...] = ()  # what was made of implausible fields (the same text for every such frame)
    keep: np.ndarray | None = None  # (n_in,) bool: the source points that became the frame's, in order


def _first(fields: dict, names: tuple[str, ...]) -> tuple[str | None, np.ndarray | None]:
    lower = {k.lower(): k for k in fields}
    for n in names:
        if n in lower:
            return lower[n], fields[lower[n]]
    return None, None


def relative_time(t: np.ndarray, stamp: float) -> np.ndarray:
    """Per-point times -> float64 seconds since `stamp` (float64, so that epoch times keep their microseconds).

    Integers are nanoseconds (Ouster `t`, Livox `timestamp`), floats are seconds (Velodyne `time`,
    Hesai `timestamp`) unless they exceed 1e15 (float nanoseconds); values that look like epoch
    times are made relative to the stamp.
    """
    if t.size == 0:
        return t
    if np.issubdtype(t.dtype, np.integer):
        t64 = t.astype(np.int64)
        if np.abs(t64).max() > _ABSOLUTE_NS:
            stamp_ns = int(round(stamp * 1e9))
            return (t64 - stamp_ns) * 1e-9
        return t64 * 1e-9
    t64 = t.astype(np.float64)
    finite = t64[np.isfinite(t64)]
    if finite.size and np.abs(finite).max() > _ABSOLUTE_NS:  # float nanoseconds since the epoch (Livox)
        return t64 * 1e-9 - stamp
    if finite.size and np.abs(finite).max() > _ABSOLUTE_SECONDS:
        return t64 - stamp
    return t64


def plausible_time(time: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """Per-point times (s since the stamp) as deskewing can use them, and a note when they were not.

    Times spanning more than a sweep are of unknown meaning and dropped (no deskew rather than a wrong one); a
    sweep that lies seconds away from its stamp (a sensor clock not synchronised with the stamps) is re-based
    to start at the stamp."""
    finite = time[np.isfinite(time)]
    if not finite.size:
        return time, None
    lo, hi = float(finite.min()), float(finite.max())
    if hi - lo > _MAX_SWEEP_S:
        return None, f"per-point times span more than {_MAX_SWEEP_S:g} s (no sweep lasts that long); dropped"
    if max(abs(lo), abs(hi)) > _MAX_SWEEP_S:
        return time - lo, (f"per-point times lie more than {_MAX_SWEEP_S:g} s from the frame stamp (another "
                           "clock?); re-based to start at the stamp")
    return time, None


def fields_to_frame(fields: dict[str, np.ndarray], stamp: float, where: str) -> Converted:
    """Build a Frame from raw named fields. Missing x/y/z, or fields of unequal length -> SogmError."""
    lower = {k.lower() for k in fields}
    missing = [k for k in ("x", "y", "z") if k not in lower]
    if missing:
        have = ", ".join(fields) or "none"
        raise SogmError(f"missing point field(s) {', '.join(missing)} (fields: {have})", where)
    n = {len(np.asarray(a)) for a in fields.values()}
    if len(n) != 1:
        raise SogmError(f"point fields have different lengths {sorted(n)}", where)
    if not np.isfinite(stamp):
        raise SogmError("frame stamp is not finite", where)
    get = lambda name: _first(fields, (name,))[1]  # noqa: E731
    xyz = np.column_stack([get("x"), get("y"), get("z")]).astype(np.float64)
    keep = np.isfinite(xyz).all(axis=1)
    with np.errstate(invalid="ignore"):
        keep &= np.square(xyz).sum(1) >= _NO_RETURN_RANGE ** 2
    _, rng = _first(fields, RANGE_NAMES)
    if rng is not None:
        rng = np.asarray(rng, np.float64)
        keep &= np.isfinite(rng) & (rng != 0)

    _, t = _first(fields, TIME_NAMES)
    time, time_note = (None, None) if t is None else plausible_time(relative_time(np.asarray(t), stamp))
    time = None if time is None else time.astype(np.float32)
    if time is not None:
        keep &= np.isfinite(time)

    ring_name, r = _first(fields, RING_NAMES)
    ring = None
    if r is not None:
        r = np.asarray(r)
        if not np.issubdtype(r.dtype, np.integer):
            keep &= np.isfinite(r)
        rk = r[keep]
        if rk.size and (rk.min() < 0 or rk.max() > np.iinfo(np.uint16).max or np.any(rk != np.round(rk))):
            raise SogmError(f"field {ring_name!r} is not a laser index (values {rk.min()}..{rk.max()})", where)
        ring = np.zeros(len(r), np.uint16)
        ring[keep] = rk.astype(np.uint16)

    _, i = _first(fields, INTENSITY_NAMES)
    intensity = None if i is None else np.asarray(i).astype(np.float32)
    if intensity is not None:
        keep &= np.isfinite(intensity)

    n_in = len(xyz)
    n_keep = int(keep.sum())
    notes = () if time_note is None else (time_note,)
    if n_keep == 0:
        return Converted(None, n_in, n_in, notes, keep)
    sel = lambda a: None if a is None else a[keep]  # noqa: E731
    frame = Frame(float(stamp), xyz[keep].astype(np.float32), sel(time), sel(ring), sel(intensity))
    if not np.isfinite(frame.points).all():  # finite in float64 but overflowing float32
        raise SogmError("point coordinates overflow float32", where)
    return Converted(frame.validate(where), n_in, n_in - n_keep, notes, keep)
