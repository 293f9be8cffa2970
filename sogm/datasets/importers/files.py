"""Frame sources made of files: a folder of .ply / .pcd / KITTI .bin frames, and UTIn3D runs.

Stamps come from `times.txt` (KITTI: one stamp per frame, in file order) when present, else from
the file names: `<seconds>.ply` (any decimals), `<nanoseconds>.ply` (>= 1e17) or, for plain frame
numbers like KITTI's `000042.bin`, `index / rate`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sogm.datasets.importers.pcd import read_pcd
from sogm.datasets.ply import read_ply
from sogm.errors import SogmError
from sogm.io import read_input_bytes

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
    from sogm.io import write_bytes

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


def _read_times(path: Path, n: int) -> np.ndarray:
    try:
        t = np.loadtxt(path, ndmin=1, dtype=np.float64, comments="#")
    except ValueError as e:
        raise SogmError(f"corrupt stamp file: {e}", path) from None
    if t.ndim != 1:
        raise SogmError(f"expected one stamp per line, got {t.shape[1]} columns", path)
    if len(t) != n:
        raise SogmError(f"has {len(t)} stamps for {n} frame files", path)
    return t


def _stamps_from_names(files: list[Path], rate: float) -> tuple[np.ndarray, list[str]]:
    notes = []
    stems = [p.stem for p in files]
    try:
        values = [float(s) for s in stems]
    except ValueError:
        bad = next(s for s in stems if not _is_float(s))
        raise SogmError(f"cannot read a stamp from file name {bad!r}: name frames by their stamp "
                        "(seconds) or add times.txt with one stamp per frame", files[0].parent) from None
    v = np.array(values)
    if all(s.isdigit() for s in stems) and v.max() < 1e9:  # frame numbers, not stamps
        notes.append(f"file names are frame numbers; stamps = number / {rate:g} Hz (use --rate or times.txt)")
        return v / rate, notes
    if all(s.isdigit() for s in stems) and v.min() >= 1e17:
        return np.array([int(s) for s in stems], dtype=np.int64) * 1e-9, notes
    return v, notes


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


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


def folder_source(src: Path, rate: float = 10.0, name: str | None = None) -> SessionSource:
    """A folder of frame files (one suffix), ordered by stamp."""
    src = Path(src)
    d = _frame_dir(src)
    # hidden files are no frames: macOS "._NAME" copies on USB drives, temporaries of interrupted writes
    files = [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES
             and not p.name.startswith(".")]
    if not files:
        raise SogmError(f"no frame files ({', '.join(FRAME_SUFFIXES)}) in folder", d)
    suffixes = sorted({p.suffix.lower() for p in files})
    if len(suffixes) > 1:
        raise SogmError(f"folder mixes frame types {', '.join(suffixes)}; keep one type per folder", d)
    times = next((p for p in (d / "times.txt", d.parent / "times.txt") if p.is_file()), None)
    notes = []
    if times is not None:
        files.sort(key=lambda p: (float(p.stem) if _is_float(p.stem) else np.inf, p.name))  # file order
        stamps = _read_times(times, len(files))
        check_increasing(stamps, times, [f"line {i + 1} ({files[i].name})" for i in range(len(files))])
        notes.append(f"stamps from {times}")
    else:
        stamps, notes = _stamps_from_names(files, rate)
        order = np.argsort(stamps, kind="stable")
        files, stamps = [files[i] for i in order], stamps[order]
        check_increasing(stamps, d, [p.name for p in files])
    rounded = np.round(stamps, 6)
    if np.any(np.diff(rounded) <= 0):
        k = int(np.argmax(np.diff(rounded) <= 0))
        raise SogmError(f"stamps of {files[k].name} and {files[k + 1].name} agree to the microsecond", d)

    def frames() -> Iterator[RawFrame]:
        for p, s in zip(files, stamps):
            yield RawFrame(float(s), str(p), lambda p=p: read_points_file(p))

    fmt = {".ply": "ply", ".pcd": "pcd", ".bin": "kitti"}[suffixes[0]]
    return SessionSource(name or src.name, str(src.resolve()), f"folder/{fmt}", len(files), frames,
                         stamps=stamps, notes=notes)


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
