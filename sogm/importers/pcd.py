"""PCD (Point Cloud Library) reader and writer, numpy-vectorised.

Reads DATA ascii, binary and binary_compressed (LZF, fields stored column by column); writes ascii
or binary. Fields with COUNT > 1 keep only their first element. Every problem raises SogmError.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import atomic_path, read_input_bytes

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
          ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def lzf_decompress(src: bytes, out_size: int, where: str | Path) -> bytes:
    """Decompress an LZF stream of known output size (the format PCD binary_compressed uses).

    The stream is a sequence of tokens: a literal run (ctrl < 32: ctrl + 1 bytes follow) or a
    back-reference (length ctrl >> 5 (+ next byte when 7) + 2, offset from the low bits + next byte).
    One Python step per token; runs are copied as slices.
    """
    out = bytearray(out_size)
    ip, op, n = 0, 0, len(src)
    try:
        while ip < n:
            ctrl = src[ip]
            ip += 1
            if ctrl < 32:
                run = ctrl + 1
                if ip + run > n or op + run > out_size:
                    raise IndexError
                out[op:op + run] = src[ip:ip + run]
                ip += run
                op += run
                continue
            length = ctrl >> 5
            if length == 7:
                length += src[ip]
                ip += 1
            length += 2
            ref = op - ((ctrl & 0x1F) << 8) - src[ip] - 1
            ip += 1
            if ref < 0 or op + length > out_size:
                raise IndexError
            dist = op - ref
            if dist >= length:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlapping copy repeats the last `dist` bytes
                pattern = bytes(out[ref:op])
                out[op:op + length] = (pattern * (length // dist + 1))[:length]
            op += length
    except IndexError:
        raise SogmError("corrupt PCD binary_compressed data (bad LZF stream)", where) from None
    if op != out_size:
        raise SogmError(f"corrupt PCD binary_compressed data ({op} of {out_size} bytes decoded)", where)
    return bytes(out)


def _parse_header(data: bytes, path: Path) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise SogmError("corrupt PCD header (no DATA line)", path)
        line = data[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        key = key.upper()
        if key not in _HEADER_KEYS:
            raise SogmError(f"corrupt PCD header: unknown line {line[:40]!r}", path)
        header[key] = vals
        if key == "DATA":
            return header, pos


def read_pcd(path: str | Path) -> dict[str, np.ndarray]:
    """Return {field name: (N,) array} from a PCD file (organised clouds are flattened row-major)."""
    path = Path(path)
    data = read_input_bytes(path)
    if not data.strip():
        raise SogmError("empty file", path)
    header, body_start = _parse_header(data, path)
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise SogmError(f"corrupt PCD header: no {key} line", path)
    names = header["FIELDS"]
    count = header.get("COUNT", ["1"] * len(names))
    if not (len(names) == len(header["SIZE"]) == len(header["TYPE"]) == len(count)):
        raise SogmError("corrupt PCD header: FIELDS, SIZE, TYPE and COUNT differ in length", path)
    try:
        sizes, counts = [int(s) for s in header["SIZE"]], [int(c) for c in count]
        n_points = int(header["POINTS"][0]) if "POINTS" in header else \
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError):
        raise SogmError("corrupt PCD header: non-integer SIZE, COUNT or POINTS", path) from None
    kinds = []
    for name, t, s, c in zip(names, header["TYPE"], sizes, counts):
        if (t.upper(), s) not in _TYPES or c < 1:
            raise SogmError(f"corrupt PCD header: field {name!r} has TYPE {t} SIZE {s} COUNT {c}", path)
        kinds.append(_TYPES[(t.upper(), s)])
    if n_points < 0:
        raise SogmError("corrupt PCD header: negative POINTS", path)
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    body = data[body_start:]

    # Names may repeat (PCL pads with '_'): keep the first of each, skip the rest.
    keep = [i for i, nm in enumerate(names) if nm != "_" and nm not in names[:i]]
    if mode == "ascii":
        width = sum(counts)
        try:
            vals = np.array(body.split(), dtype=np.float64)
        except ValueError:
            raise SogmError("corrupt ASCII PCD body (non-numeric value)", path) from None
        if vals.size < n_points * width:
            raise SogmError(f"truncated PCD: {vals.size // max(width, 1)} of {n_points} points", path)
        rows = vals[: n_points * width].reshape(n_points, width)
        starts = np.cumsum([0] + counts[:-1])
        return {names[i]: rows[:, starts[i]].astype(kinds[i]) for i in keep}
    if mode == "binary":
        dtype = np.dtype([(f"f{i}", "<" + k, (c,)) if c > 1 else (f"f{i}", "<" + k)
                          for i, (k, c) in enumerate(zip(kinds, counts))])
        need = n_points * dtype.itemsize
        if len(body) < need:
            raise SogmError(f"truncated PCD: {len(body)} of {need} bytes of point data", path)
        arr = np.frombuffer(body, dtype=dtype, count=n_points)
        col = lambda i: arr[f"f{i}"] if counts[i] == 1 else arr[f"f{i}"][:, 0]  # noqa: E731
        return {names[i]: col(i).astype(kinds[i]) for i in keep}
    if mode == "binary_compressed":
        if len(body) < 8:
            raise SogmError("truncated PCD: binary_compressed sizes missing", path)
        csize, usize = np.frombuffer(body[:8], "<u4")
        if len(body) < 8 + int(csize):
            raise SogmError(f"truncated PCD: {len(body) - 8} of {csize} compressed bytes", path)
        need = n_points * sum(s * c for s, c in zip(sizes, counts))
        if int(usize) != need:
            raise SogmError(f"corrupt PCD: uncompressed size {usize} does not match {need} for the fields", path)
        raw = lzf_decompress(body[8:8 + int(csize)], int(usize), path)
        out, off = {}, 0
        for i, (k, s, c) in enumerate(zip(kinds, sizes, counts)):
            block = np.frombuffer(raw, "<" + k, count=n_points * c, offset=off).reshape(n_points, c)
            off += n_points * s * c
            if i in keep:
                out[names[i]] = block[:, 0].copy()
        return out
    raise SogmError(f"unsupported PCD DATA mode {mode!r} (expected ascii, binary, binary_compressed)", path)


def write_pcd(path: str | Path, fields: dict[str, np.ndarray], binary: bool = True) -> None:
    """Atomically write {name: (N,) array} as an unorganised PCD (DATA binary or ascii)."""
    names = list(fields)
    cols = [np.asarray(fields[k]) for k in names]
    n = len(cols[0]) if cols else 0
    inv = {v: k for k, v in _TYPES.items()}
    spec = []
    for name, c in zip(names, cols):
        if c.ndim != 1 or len(c) != n:
            raise SogmError(f"field {name!r} has shape {c.shape}, expected ({n},)", path)
        if c.dtype.str[1:] not in inv:
            raise SogmError(f"field {name!r} has unsupported dtype {c.dtype}", path)
        spec.append(inv[c.dtype.str[1:]])
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(names),
              "SIZE " + " ".join(str(s) for _, s in spec), "TYPE " + " ".join(t for t, _ in spec),
              "COUNT " + " ".join("1" for _ in names), f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
              f"POINTS {n}", f"DATA {'binary' if binary else 'ascii'}"]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            if binary:
                rec = np.empty(n, dtype=[(f"f{i}", c.dtype.newbyteorder("<")) for i, c in enumerate(cols)])
                for i, c in enumerate(cols):
                    rec[f"f{i}"] = c
                f.write(rec.tobytes())
            else:
                table = np.column_stack([c.astype(np.float64) for c in cols]) if cols else np.zeros((0, 0))
                fmts = ["%.9g" if c.dtype.kind == "f" else "%d" for c in cols]
                np.savetxt(f, table, fmt=fmts)
