"""Minimal, strict PLY point-cloud reader/writer (vertex element only), numpy-vectorised.

Reads ascii and binary (little/big endian) files with any scalar vertex properties;
writes binary little endian. Every problem raises SogmError naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, read_input_bytes

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
              "u4": "uint", "f4": "float", "f8": "double"}


def _header_lines(data: bytes, path: Path) -> tuple[list[str], int]:
    """Header lines up to 'end_header' and the offset where the body starts (LF or CRLF endings)."""
    lines, pos = [], 0
    while True:
        nl = data.find(b"\n", pos)
        line = data[pos:] if nl < 0 else data[pos:nl]
        text = line.decode("ascii", errors="replace").strip()
        if text == "end_header":
            return lines, len(data) if nl < 0 else nl + 1
        if nl < 0:
            raise SogmError("corrupt PLY header (no end_header)", path)
        lines.append(text)
        pos = nl + 1


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Return {property name: (N,) array} for the vertex element of a PLY file."""
    path = Path(path)
    data = read_input_bytes(path)
    if not data.startswith(b"ply"):
        raise SogmError("not a PLY file (missing 'ply' magic)", path)
    header, body_start = _header_lines(data, path)
    fmt, count, props, in_vertex, seen_other_before = None, None, [], False, False
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] == "element":
            in_vertex = len(tok) == 3 and tok[1] == "vertex"
            if in_vertex:
                try:
                    count = int(tok[2])
                except ValueError:
                    raise SogmError(f"corrupt PLY header: bad vertex count {tok[2]!r}", path) from None
            elif count is None:
                seen_other_before = True
        elif tok[0] == "property" and in_vertex:
            if len(tok) > 1 and tok[1] == "list":
                raise SogmError("PLY vertex list properties are not supported", path)
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise SogmError(f"corrupt PLY header: bad property line {line!r}", path)
            if any(tok[2] == name for name, _ in props):
                raise SogmError(f"corrupt PLY header: vertex property {tok[2]!r} occurs twice", path)
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise SogmError(f"unsupported PLY format {fmt!r}", path)
    if count is None or count < 0:
        raise SogmError("PLY file has no vertex element", path)
    if seen_other_before:
        raise SogmError("PLY elements before 'vertex' are not supported", path)
    if not props and count:
        raise SogmError("PLY vertex element has no properties", path)
    body = data[body_start:]
    if fmt == "ascii":
        try:
            rows = np.array(body.split(), dtype=np.float64)
        except ValueError:
            raise SogmError("corrupt ASCII PLY body (non-numeric value)", path) from None
        if rows.size < count * len(props):
            raise SogmError(f"truncated PLY: expected {count} vertices", path)
        rows = rows[: count * len(props)].reshape(count, len(props))
        return {name: rows[:, i].astype(t) for i, (name, t) in enumerate(props)}
    endian = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, endian + t) for name, t in props])
    need = count * dtype.itemsize
    if len(body) < need:
        raise SogmError(f"truncated PLY: {len(body)} of {need} bytes of vertex data", path)
    arr = np.frombuffer(body, dtype=dtype, count=count)
    return {name: arr[name].astype(arr.dtype[name].newbyteorder("=")) for name in arr.dtype.names}


def write_ply(path: str | Path, fields: dict[str, np.ndarray]) -> None:
    """Atomically write {name: (N,) array} as a binary little endian PLY."""
    names = list(fields)
    n = len(next(iter(fields.values()))) if fields else 0
    cols = []
    for name in names:
        a = np.asarray(fields[name])
        if a.ndim != 1 or len(a) != n:
            raise SogmError(f"field {name!r} has shape {a.shape}, expected ({n},)", path)
        if a.dtype.str[1:] not in _NP_TO_PLY or not name or any(c.isspace() for c in name):
            raise SogmError(f"field {name!r} of dtype {a.dtype} cannot be written to PLY "
                            f"(types: {', '.join(sorted(_NP_TO_PLY))})", path)
        cols.append(a.astype(a.dtype.newbyteorder("<")))
    dtype = np.dtype([(name, c.dtype) for name, c in zip(names, cols)])
    rec = np.empty(n, dtype=dtype)
    for name, c in zip(names, cols):
        rec[name] = c
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_NP_TO_PLY[c.dtype.str[1:]]} {name}" for name, c in zip(names, cols)]
    header.append("end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write("\n".join(header).encode("ascii"))
            f.write(rec.tobytes())
