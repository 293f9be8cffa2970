"""Frame sources made of files: a folder of .ply / .pcd / KITTI .bin frames, and UTIn3D runs.

Stamps come from `times.txt` (KITTI: one stamp per frame, in file order) when present, else from
the file names: `<seconds>.ply` (any decimals), `<seconds>_<nanoseconds>.ply`, `<seconds>.<nanoseconds>` as
ROS 2's pcl_ros writes them (nanoseconds not zero-padded: told apart from decimals by which reading gives the
steadier frame rate), whole numbers in s, ms, us or ns (the unit whose median frame spacing is 0.01-2 s; ns
from 1e17 on) or, for plain frame numbers below 1e9 like KITTI's `000042.bin`, `index / rate`.
A times.txt in ms, us or ns is read the same way. Several folders (say train/ and val/ of one drive) make one
sequence: each folder's times.txt, or the names of all of them read together, then sorted by stamp.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import read_input_bytes, write_bytes
from sogm.data.ply import read_ply
from sogm.importers.pcd import read_pcd

FRAME_SUFFIXES = (".ply", ".pcd", ".bin")


@dataclass
class RawFrame:
    """One frame of a source before conversion: its stamp and a loader for its named fields."""

    stamp: float
    where: str  # names the file or message in messages
    load: Callable[[], dict[str, np.ndarray]]


@dataclass
class SessionSource:
    """Everything an importer offers for one session."""

    name: str  # default session id
    source: str  # what was read (path, plus topic for bags)
    format: str
    count: int  # number of frames the source holds
    frames: Callable[[], Iterator[RawFrame]]
    stamps: np.ndarray | None = None  # known before reading, for checking poses up front
    notes: list[str] = field(default_factory=list)  # warnings to print with the summary
    aside: tuple[str, ...] = ()  # raw fields kept beside each frame (import/<stamp>.npz), index-aligned with it
    sensor: dict = field(default_factory=dict)  # what the source knows of the sensor (over meta.json's estimate)
    meta: dict = field(default_factory=dict)  # more for meta.json (the source's layout)
    # poses the source offers instead of a pose file, by name (bags: "tf", "odom"; sogm.importers.tf.TransformPoses)
    odometry: dict = field(default_factory=dict)


def read_kitti_bin(path: str | Path) -> dict[str, np.ndarray]:
    """KITTI velodyne .bin: float32 x, y, z, intensity per point."""
    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:  # a sweep without returns (the frame is then skipped)
        return {k: np.zeros(0, np.float32) for k in ("x", "y", "z", "intensity")}
    raw = read_input_bytes(path)
    if len(raw) % 16:
        raise SogmError(f"size {len(raw)} bytes is not a multiple of 16 (float32 x, y, z, intensity); "
                        "truncated or not a KITTI .bin", path)
    a = np.frombuffer(raw, "<f4").reshape(-1, 4)
    return {"x": a[:, 0].copy(), "y": a[:, 1].copy(), "z": a[:, 2].copy(), "intensity": a[:, 3].copy()}


def write_kitti_bin(path: str | Path, points: np.ndarray, intensity: np.ndarray) -> None:
    write_bytes(path, np.column_stack([points, intensity]).astype("<f4").tobytes())


def read_points_file(path: Path) -> dict[str, np.ndarray]:
    suffix = path.suffix.lower()
    if suffix == ".ply":
        if path.stat().st_size == 0:
            raise SogmError("empty file", path)
        return read_ply(path)
    if suffix == ".pcd":
        return read_pcd(path)
    if suffix == ".bin":
        return read_kitti_bin(path)
    raise SogmError(f"unknown frame file type {suffix!r} (expected {', '.join(FRAME_SUFFIXES)})", path)


def _frame_dir(src: Path) -> Path:
    if not any(p.suffix.lower() in FRAME_SUFFIXES for p in src.iterdir()) and (src / "velodyne").is_dir():
        return src / "velodyne"  # KITTI odometry: sequences/NN/velodyne/*.bin
    return src


# Frame spacings a lidar can have (s): what decides the unit of whole-number stamps.
_SPACING_S = (0.01, 2.0)
_UNITS = ((1.0, "s"), (1e-3, "ms"), (1e-6, "us"), (1e-9, "ns"))
_STAMP_NAME = re.compile(r"^(\d+)(?:([._])(\d+))?$")


def _unit_by_spacing(values: np.ndarray) -> tuple[float, str] | None:
    """The unit (scale to seconds, name) in which the median spacing of `values` is a lidar's; None if none."""
    d = np.diff(np.sort(np.asarray(values, np.float64)))
    d = d[d > 0]
    if not len(d):
        return None
    med = float(np.median(d))
    return next(((k, u) for k, u in _UNITS if _SPACING_S[0] <= med * k <= _SPACING_S[1]), None)


def _irregularity(values: np.ndarray) -> float:
    """Median absolute deviation of the frame spacing over its median (0: a steady rate)."""
    d = np.diff(np.sort(values))
    med = np.median(d) if len(d) else 0.0
    return float(np.median(np.abs(d - med)) / med) if med > 0 else np.inf


def _read_times(path: Path, n: int) -> tuple[np.ndarray, list[str]]:
    try:
        t = np.loadtxt(path, ndmin=1, dtype=np.float64, comments="#")
    except ValueError as e:
        raise SogmError(f"corrupt stamp file: {e}", path) from None
    if t.ndim != 1:
        raise SogmError(f"expected one stamp per line, got {t.shape[1]} columns", path)
    if len(t) != n:
        raise SogmError(f"has {len(t)} stamps for {n} frame files", path)
    unit = _unit_by_spacing(t)
    if unit is not None and unit[0] < 1:
        return t * unit[0], [f"stamps of {path} read as {unit[1]} (median spacing {np.median(np.diff(t)):g})"]
    return t, []


def _stamps_from_names(files: list[Path], rate: float) -> tuple[np.ndarray, list[str]]:
    notes = []
    stems = [p.stem for p in files]
    parts = [_STAMP_NAME.match(s) for s in stems]
    bad = next((s for s, m in zip(stems, parts) if m is None), None)
    if bad is not None:
        raise SogmError(f"cannot read a stamp from file name {bad!r}: name frames by their stamp "
                        "(seconds) or add times.txt with one stamp per frame", files[0].parent)
    whole = np.array([int(m.group(1)) for m in parts], dtype=np.int64)
    fracs = [m.group(3) for m in parts]
    if all(f is None for f in fracs):  # whole numbers: frame numbers, or stamps in some unit
        if whole.max() < 1e9:
            notes.append(f"file names are frame numbers; stamps = number / {rate:g} Hz (use --rate or times.txt)")
            return whole / rate, notes
        if whole.min() >= 1e17:
            return whole * 1e-9, notes
        unit = _unit_by_spacing(whole)
        if unit is None:
            raise SogmError("cannot tell the unit of the stamps in the file names (their median spacing fits no "
                            "lidar rate in s, ms, us or ns): add times.txt with one stamp (s) per frame",
                            files[0].parent)
        if unit[0] < 1:
            notes.append(f"file names read as stamps in {unit[1]}")
        return whole * unit[0], notes
    frac = ["0" if f is None else f for f in fracs]
    nanos = [m.group(2) == "_" for m in parts]
    if any(len(f) > 9 for f, is_ns in zip(frac, nanos) if is_ns):
        raise SogmError("file names <seconds>_<nanoseconds> need at most 9 digits after '_'", files[0].parent)
    as_ns = whole + np.array([int(f) * 1e-9 for f in frac])
    decimal = np.array([float(f"{m.group(1)}.{f}") for m, f in zip(parts, frac)])  # as float(name) always read them
    if all(nanos):
        return as_ns, notes
    if not any(nanos) and len({len(f) for f in frac}) > 1 and max(map(len, frac)) <= 9 \
            and _irregularity(as_ns) < 0.5 * _irregularity(decimal):
        notes.append("file names read as <seconds>.<nanoseconds> without zero padding (as ROS 2's pcl_ros writes "
                     "them): that reading gives the steadier frame rate")
        return as_ns, notes
    if any(nanos):
        raise SogmError("file names mix <seconds>_<nanoseconds> and other stamps", files[0].parent)
    return decimal, notes


def _file_order(p: Path) -> tuple:
    """Sort key of frame files whose stamps come from times.txt: by the number in the name, else by name."""
    m = _STAMP_NAME.match(p.stem)
    return (int(m.group(1)), int(m.group(3) or 0), p.name) if m else (np.inf, 0, p.name)


def check_increasing(stamps: np.ndarray, where: str | Path, names: list[str]) -> None:
    """Strictly increasing stamps, else SogmError naming the first offending pair."""
    if not np.isfinite(stamps).all():
        k = int(np.argmin(np.isfinite(stamps)))
        raise SogmError(f"stamp of {names[k]} is not finite", where)
    d = np.diff(stamps)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        what = "repeats" if d[k] == 0 else "goes back from"
        raise SogmError(f"non-monotonic stamps: {names[k + 1]} ({stamps[k + 1]:.6f}) {what} "
                        f"{names[k]} ({stamps[k]:.6f})", where)


@dataclass
class FrameListing:
    """The frame files of one or more folders, in stamp order, with their stamps."""

    files: list[Path]
    stamps: np.ndarray
    notes: list[str]
    suffixes: list[str]  # the frame file types found (lower case)


def _folder_files(src: Path, suffixes: tuple[str, ...]) -> tuple[Path, list[Path]]:
    d = _frame_dir(src) if suffixes == FRAME_SUFFIXES else src
    # hidden files are no frames: macOS "._NAME" copies on USB drives, temporaries of interrupted writes
    files = [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith(".")]
    if not files:
        raise SogmError(f"no frame files ({', '.join(suffixes)}) in folder", d)
    return d, files


def _times_file(d: Path) -> Path | None:
    beside = [d / "times.txt"] + ([d.parent / "times.txt"] if d.name == "velodyne" else [])  # KITTI: sequences/NN/
    return next((p for p in beside if p.is_file()), None)


def _folder_stamps(d: Path, files: list[Path], rate: float, times: Path | None) -> tuple[list, np.ndarray, list]:
    """One folder's files in stamp order, their stamps (times.txt, else the names) and notes."""
    if times is not None:
        files = sorted(files, key=_file_order)
        stamps, notes = _read_times(times, len(files))
        check_increasing(stamps, times, [f"line {i + 1} ({files[i].name})" for i in range(len(files))])
        return files, stamps, notes
    stamps, notes = _stamps_from_names(files, rate)
    order = np.argsort(stamps, kind="stable")
    return [files[i] for i in order], stamps[order], notes


def frame_listing(srcs: Path | list[Path], rate: float = 10.0, suffixes: tuple[str, ...] = FRAME_SUFFIXES,
                  one_type: bool = True) -> FrameListing:
    """The frame files of SRC folders (several folders become one sequence), ordered by stamp; stamps from each
    folder's times.txt, else from the file names (read together over all the folders). `one_type`: files of
    one suffix only."""
    srcs = [Path(srcs)] if isinstance(srcs, (str, Path)) else [Path(s) for s in srcs]
    found = [_folder_files(s, suffixes) for s in srcs]
    types = sorted({p.suffix.lower() for _, f in found for p in f})
    if one_type and len(types) > 1:
        where = found[0][0] if len(found) == 1 else found[0][0].parent
        raise SogmError(f"folder mixes frame types {', '.join(types)}; keep one type per folder", where)
    times = [_times_file(d) for d, _ in found]
    if len(found) == 1 or any(t is not None for t in times):
        parts = [_folder_stamps(d, f, rate, t) for (d, f), t in zip(found, times)]
        files = [p for f, _, _ in parts for p in f]
        stamps = np.concatenate([s for _, s, _ in parts])
        notes = list(dict.fromkeys(n for _, _, ns in parts for n in ns))
    else:  # whole-number names are read in one unit over all the folders
        files, stamps, notes = _folder_stamps(found[0][0], [p for _, f in found for p in f], rate, None)
    order = np.argsort(stamps, kind="stable")
    files, stamps = [files[i] for i in order], stamps[order]
    where = found[0][0] if len(found) == 1 else found[0][0].parent
    names = [p.name if len(found) == 1 else f"{p.parent.name}/{p.name}" for p in files]
    if len(found) > 1 or times[0] is None:
        check_increasing(stamps, where, names)
    rounded = np.round(stamps, 6)
    if np.any(np.diff(rounded) <= 0):
        k = int(np.argmax(np.diff(rounded) <= 0))
        raise SogmError(f"stamps of {names[k]} and {names[k + 1]} agree to the microsecond", where)
    return FrameListing(files, stamps, notes, types)


def source_name(srcs: list[Path]) -> str:
    """The default session name of SRC folders: the folder's name; several folders beside one another (train/,
    val/): their parent's."""
    full = [Path(s).absolute() for s in srcs]
    if len(full) > 1 and len({s.parent for s in full}) == 1:
        return full[0].parent.name
    return Path(srcs[0]).name


def folder_source(src: Path | list[Path], rate: float = 10.0, name: str | None = None) -> SessionSource:
    """A folder of frame files (one suffix), or several such folders as one session, ordered by stamp."""
    srcs = [Path(src)] if isinstance(src, (str, Path)) else [Path(s) for s in src]
    listing = frame_listing(srcs, rate)
    files, stamps = listing.files, listing.stamps

    def frames() -> Iterator[RawFrame]:
        for p, s in zip(files, stamps):
            yield RawFrame(float(s), str(p), lambda p=p: read_points_file(p))

    fmt = {".ply": "ply", ".pcd": "pcd", ".bin": "kitti"}[listing.suffixes[0]]
    return SessionSource(name or source_name(srcs), " + ".join(str(s.resolve()) for s in srcs), f"folder/{fmt}",
                         len(files), frames, stamps=stamps, notes=listing.notes)


def utin3d_runs(src: Path) -> list[Path]:
    """The run folders of a UTIn3D layout: SRC/runs/<date>/velodyne_frames, SRC = runs/, or SRC = one run."""
    src = Path(src)
    if (src / "velodyne_frames").is_dir():
        return [src]
    runs_dir = src / "runs" if (src / "runs").is_dir() else src
    runs = sorted(p for p in runs_dir.iterdir() if (p / "velodyne_frames").is_dir())
    if not runs:
        raise SogmError("not a UTIn3D layout (no runs/<date>/velodyne_frames/)", src)
    return runs


def utin3d_sources(src: Path) -> list[SessionSource]:
    out = []
    for run in utin3d_runs(src):
        s = folder_source(run / "velodyne_frames", name=run.name)
        s.source, s.format = str(run.resolve()), "utin3d"
        out.append(s)
    return out
