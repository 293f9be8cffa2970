"""Decode sensor_msgs/PointCloud2 payloads with one numpy view, no per-point Python."""

from __future__ import annotations

import numpy as np

from sogm.core.errors import SogmError

# sensor_msgs/PointField datatype constants -> numpy kind
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def decode_pointcloud2(msg, where: str) -> dict[str, np.ndarray]:
    """PointCloud2 message (rosbags' or rclpy's: data as an array, bytes or array('B')) -> {field name:
    (height * width,) array}, rows of an organised cloud flattened in order. Honors field offsets and datatypes,
    point_step, row_step padding and is_bigendian. Fields with count > 1 keep their first element; repeated names
    keep the first."""
    h, w, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    raw = msg.data
    if isinstance(raw, (bytes, bytearray, memoryview)) or hasattr(raw, "typecode"):  # rclpy: array('B') or bytes
        data = np.frombuffer(raw, np.uint8)
    else:
        data = np.asarray(raw, dtype=np.uint8).reshape(-1)
    if h * w == 0:
        return {f.name: np.zeros(0, DATATYPES.get(int(f.datatype), "f4")) for f in msg.fields}
    if step <= 0:
        raise SogmError(f"PointCloud2 point_step is {step}", where)
    row_step = row_step if row_step > 0 else w * step
    if row_step < w * step:
        raise SogmError(f"PointCloud2 row_step {row_step} < width {w} x point_step {step}", where)
    need = (h - 1) * row_step + w * step
    if data.size < need:
        raise SogmError(f"PointCloud2 data has {data.size} bytes, expected {need} "
                        f"({h} x {w} points of {step} bytes)", where)
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        dt = int(f.datatype)
        if dt not in DATATYPES:
            raise SogmError(f"PointCloud2 field {f.name!r} has unknown datatype {dt}", where)
        size = np.dtype(DATATYPES[dt]).itemsize
        if int(f.offset) < 0 or int(f.offset) + size > step:
            raise SogmError(f"PointCloud2 field {f.name!r} at offset {f.offset} exceeds point_step {step}", where)
        if f.name in names or not f.name:
            continue
        names.append(f.name)
        formats.append(endian + DATATYPES[dt])
        offsets.append(int(f.offset))
    if not names:
        raise SogmError("PointCloud2 has no fields", where)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if row_step == w * step:
        rows = data[: h * row_step]
    else:  # drop the padding at the end of every row
        pad = np.zeros(h * row_step, np.uint8)
        pad[: min(data.size, h * row_step)] = data[: h * row_step]
        rows = pad.reshape(h, row_step)[:, : w * step].reshape(-1)
    points = np.ascontiguousarray(rows).view(dtype)
    return {n: points[n].astype(points.dtype[n].newbyteorder("=")) for n in names}


_KIND_TO_DATATYPE = {v: k for k, v in DATATYPES.items()}


def encode_pointcloud2(fields: dict[str, np.ndarray], height: int = 1, is_bigendian: bool = False,
                       row_padding: int = 0) -> dict:
    """{name: (height * width,) array} -> the PointCloud2 attributes (fields as (name, offset,
    datatype) tuples, data as uint8). Points are packed without gaps; `row_padding` bytes end every
    row, as some drivers do. The inverse of decode_pointcloud2, for writing bags."""
    names = list(fields)
    cols = [np.asarray(fields[k]) for k in names]
    n = len(cols[0]) if cols else 0
    if n % height:
        raise SogmError(f"{n} points do not fill {height} rows")
    width = n // height
    endian = ">" if is_bigendian else "<"
    dtype = np.dtype([(k, endian + c.dtype.str[1:]) for k, c in zip(names, cols)])
    for k, c in zip(names, cols):
        if c.dtype.str[1:] not in _KIND_TO_DATATYPE:
            raise SogmError(f"field {k!r} has dtype {c.dtype}, which PointCloud2 cannot hold")
    rec = np.empty(n, dtype)
    for k, c in zip(names, cols):
        rec[k] = c
    rows = rec.view(np.uint8).reshape(height, width * dtype.itemsize)
    data = np.concatenate([rows, np.zeros((height, row_padding), np.uint8)], axis=1).reshape(-1)
    return {"height": height, "width": width, "is_bigendian": is_bigendian, "point_step": dtype.itemsize,
            "row_step": width * dtype.itemsize + row_padding, "is_dense": False, "data": data,
            "fields": [(k, dtype.fields[k][1], _KIND_TO_DATATYPE[c.dtype.str[1:]]) for k, c in zip(names, cols)]}
