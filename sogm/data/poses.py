"""The one pose convention: 4x4 float64 T_world_sensor; files in TUM format 't x y z qx qy qz qw'."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from sogm.core.errors import SogmError
from sogm.core.io import write_text


def matrices_to_tum(stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(N,) stamps and (N, 4, 4) poses -> (N, 8) TUM rows."""
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    return np.column_stack([stamps, poses[:, :3, 3], q])


def tum_to_matrices(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), poses


def write_tum(path: str | Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    stamps, poses = np.asarray(stamps, np.float64), np.asarray(poses, np.float64)
    if poses.shape != (len(stamps), 4, 4):
        raise SogmError(f"poses have shape {poses.shape}, expected ({len(stamps)}, 4, 4)", path)
    rows = matrices_to_tum(stamps, poses)
    lines = ["# t x y z qx qy qz qw  (T_world_sensor)"]
    lines += [f"{r[0]:.6f} " + " ".join(f"{v:.9f}" for v in r[1:]) for r in rows]
    write_text(path, "\n".join(lines) + "\n")


def _read_rows(path: Path, width: int, what: str) -> np.ndarray:
    """Numeric rows of a whitespace/comma separated text file; '#' lines are comments."""
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        raise SogmError("pose file not found", path) from None
    except OSError as e:
        raise SogmError(f"cannot read pose file: {e.strerror}", path) from None
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != width:
            raise SogmError(f"line {i}: expected {width} values {what}, got {len(parts)}", path)
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise SogmError(f"line {i}: non-numeric value", path) from None
    if not rows:
        raise SogmError("pose file has no poses", path)
    rows = np.array(rows)
    if not np.isfinite(rows).all():
        i = int(np.argmin(np.isfinite(rows).all(axis=1)))
        raise SogmError(f"pose {i + 1} contains NaN or inf", path)
    return rows


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (stamps (N,), poses (N, 4, 4)). Stamps must increase strictly."""
    path = Path(path)
    if not path.exists():
        raise SogmError("pose file not found", path)
    rows = _read_rows(path, 8, "'t x y z qx qy qz qw'")
    if np.any(np.diff(rows[:, 0]) <= 0):
        i = int(np.argmax(np.diff(rows[:, 0]) <= 0)) + 1
        raise SogmError(f"pose stamps are not strictly increasing (pose {i + 1})", path)
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    if np.any(norms < 1e-6):
        raise SogmError("pose file has a zero quaternion", path)
    return tum_to_matrices(rows)


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI poses: one row of 12 values (3x4, row-major) per frame -> (N, 4, 4)."""
    vals = _read_rows(Path(path), 12, "(3x4 row-major)")
    poses = np.tile(np.eye(4), (len(vals), 1, 1))
    poses[:, :3, :] = vals.reshape(-1, 3, 4)
    return poses


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at `query` stamps: linear in translation, slerp in rotation, clamped at the ends."""
    q = np.clip(query, stamps[0], stamps[-1])
    if len(stamps) == 1:
        return np.repeat(poses[:1], len(q), axis=0)
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(q).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(q, stamps, poses[:, k, 3])
    return out
