"""Organised range images: a folder of `.npy` files (or `.npz` files holding one array), each one sweep as an
array of shape (rows, cols, C), rows the lasers.

The C channels are named by `fields` (`--fields x,y,z,intensity,range,label`: one name per channel, `_` to skip
one). Without it, C = 6 reads as x, y, z, intensity, range, label (the SqueezeSeg layout, which the ACDC
VLP-32C recordings share), C = 5 as x, y, z, intensity, range, C = 4 as x, y, z, intensity and C = 3 as x, y, z.
Names that are frame fields (sogm.importers.fields: x, y, z, time, ring, intensity, range and their aliases)
make the frame; a cell is empty (no return, dropped and counted) when its range is 0, its xyz is all zero or a
value is NaN. The row index becomes the ring field, unless a channel is named as a ring. Every other channel
(labels, ...) is kept beside the frame with each point's pixel: `import/<stamp>.npz` in the session holds one
array per such channel (the file's dtype) plus `row` and `col` (the point's cell), index-aligned with the
frame's points (`read_kept`). Every file must have the shape of the folder's first file.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import read_input_bytes
from sogm.data.log import Session
from sogm.importers.fields import FRAME_FIELD_NAMES, RING_NAMES
from sogm.importers.files import RawFrame, SessionSource, frame_listing, source_name
from sogm.importers.session_writer import aside_path

ARRAY_SUFFIXES = (".npy", ".npz")
SKIP = "_"
PIXEL_FIELDS = ("row", "col")  # each kept point's cell, always kept beside the frame
_XYZ = ("x", "y", "z")
DEFAULT_FIELDS = {3: _XYZ, 4: _XYZ + ("intensity",), 5: _XYZ + ("intensity", "range"),
                  6: _XYZ + ("intensity", "range", "label")}
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def parse_fields(text: str | None) -> tuple[str, ...] | None:
    """`--fields` ("x,y,z,intensity,range,label") -> channel names; None stays None (the default by C)."""
    if text is None:
        return None
    names = tuple(n.strip() for n in text.split(","))
    bad = [n for n in names if n != SKIP and not _NAME.match(n)]
    if bad:
        raise SogmError(f"--fields: {bad[0]!r} is not a channel name (letters, digits and '_', or '_' to skip a "
                        "channel)")
    named = [n.lower() for n in names if n != SKIP]
    dup = sorted({n for n in named if named.count(n) > 1})
    if dup:
        raise SogmError(f"--fields names {dup[0]!r} twice")
    missing = [k for k in _XYZ if k not in named]
    if missing:
        raise SogmError(f"--fields must name x, y and z (missing {', '.join(missing)})")
    reserved = [n for n in named if n in PIXEL_FIELDS]
    if reserved:
        raise SogmError(f"--fields: {reserved[0]!r} is reserved for the pixel of each point (kept as row, col)")
    return names


def read_array(path: Path) -> np.ndarray:
    """The array of a .npy file or of a .npz file holding one; SogmError naming the file otherwise."""
    data = read_input_bytes(path)
    magic = b"PK" if path.suffix.lower() == ".npz" else b"\x93NUMPY"
    if not data.startswith(magic):
        raise SogmError(f"not a {path.suffix.lower()} file (it does not start as numpy writes one)", path)
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded:
                if len(loaded.files) != 1:
                    raise SogmError(f"holds {len(loaded.files)} arrays ({', '.join(loaded.files[:5]) or 'none'}); "
                                    "expected one", path)
                loaded = loaded[loaded.files[0]]
    except SogmError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "allow_pickle" in msg or "pickled" in msg:
            raise SogmError("holds Python objects (pickled), not an array of numbers", path) from None
        raise SogmError(f"not a readable numpy array (truncated or corrupt): {msg}", path) from None
    if loaded.dtype.kind not in "biuf":
        raise SogmError(f"array of dtype {loaded.dtype}; expected numbers", path)
    return loaded


def channel_names(shape: tuple, fields: tuple[str, ...] | None, path: Path) -> tuple[str, ...]:
    """The names of an array's channels: `fields`, else the default for its channel count."""
    if len(shape) != 3:
        raise SogmError(f"array of shape {shape}; expected a range image (rows, cols, channels)", path)
    c = shape[2]
    if fields is None:
        if c not in DEFAULT_FIELDS:
            raise SogmError(f"{c} channels and no default for them: name them with --fields (e.g. "
                            "x,y,z,intensity,range,label)", path)
        return DEFAULT_FIELDS[c]
    if len(fields) != c:
        raise SogmError(f"has {c} channels but --fields names {len(fields)} ({','.join(fields)})", path)
    return fields


def range_image_fields(a: np.ndarray, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A range image (rows, cols, C) -> flat named fields, one entry per cell, with its row and col (and the
    row as ring unless a channel is a ring)."""
    rows, cols, _ = a.shape
    out = {n: a[..., k].reshape(-1) for k, n in enumerate(names) if n != SKIP}
    pixel = np.uint16 if max(rows, cols) <= np.iinfo(np.uint16).max else np.uint32
    out["row"] = np.repeat(np.arange(rows, dtype=pixel), cols)
    out["col"] = np.tile(np.arange(cols, dtype=pixel), rows)
    if not any(n.lower() in RING_NAMES for n in out):
        out["ring"] = out["row"]
    return out


def read_range_image(path: Path, names: tuple[str, ...], shape: tuple) -> dict[str, np.ndarray]:
    a = read_array(path)
    if a.shape != tuple(shape):
        raise SogmError(f"array of shape {a.shape}; the folder's range images are {tuple(shape)}", path)
    return range_image_fields(a, names)


def kept_fields(names: tuple[str, ...]) -> tuple[str, ...]:
    """The channels kept beside the frame (no frame field, not skipped), then the pixel."""
    return tuple(n for n in names if n != SKIP and n.lower() not in FRAME_FIELD_NAMES) + PIXEL_FIELDS


def array_source(src: Path | list[Path], fields: tuple[str, ...] | None = None, rate: float = 10.0,
                 name: str | None = None) -> SessionSource:
    """A folder of range-image arrays (or several folders as one session), ordered by stamp."""
    srcs = [Path(src)] if isinstance(src, (str, Path)) else [Path(s) for s in src]
    listing = frame_listing(srcs, rate, ARRAY_SUFFIXES, one_type=False)
    files, stamps = listing.files, listing.stamps
    first = read_array(files[0])
    names = channel_names(first.shape, fields, files[0])
    shape = first.shape
    aside = kept_fields(names)

    def frames() -> Iterator[RawFrame]:
        for p, s in zip(files, stamps):
            yield RawFrame(float(s), str(p), lambda p=p: read_range_image(p, names, shape))

    meta = {"range_image": {"rows": shape[0], "cols": shape[1], "channels": list(names), "dtype": str(first.dtype),
                            "kept": list(aside), "kept_path": "import/<stamp>.npz"}}
    rings = {} if any(n.lower() in RING_NAMES for n in names) else {"rings": int(shape[0])}
    return SessionSource(name or source_name(srcs), " + ".join(str(s.resolve()) for s in srcs), "npy",
                         len(files), frames, stamps=stamps, notes=listing.notes, aside=aside, sensor=rings,
                         meta=meta)


def read_kept(session: Session, i: int) -> dict[str, np.ndarray]:
    """What import kept beside the i-th frame of a session (a range image's extra channels, `row`, `col`),
    index-aligned with the frame's points."""
    p = aside_path(session.root, session.frame_path(i).stem)
    if not p.is_file():
        raise SogmError("no kept channels for this frame (imported from range images?)", p)
    with np.load(p) as d:
        return {k: d[k] for k in d.files}
