"""Poses that come with an import (--poses FILE): TUM (8 columns, matched by stamp) or KITTI
(12 columns, one row per source frame in order). Either way the result is T_world_sensor."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.data.poses import interpolate_poses, read_kitti_poses, read_tum

# A frame may lie this far outside the span of TUM pose stamps and still take the end pose.
STAMP_TOLERANCE = 0.01
# Interpolating across a longer gap between TUM pose stamps (s) guesses the motion: the import warns.
POSE_GAP = 0.5


def _columns(path: Path) -> int:
    if not path.is_file():
        raise SogmError("pose file not found", path)
    for line in path.read_text(errors="replace").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            return len(line.replace(",", " ").split())
    raise SogmError("pose file has no poses", path)


class PoseSource:
    """Poses read from a TUM or KITTI file, handed out for the frames actually imported."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.calib: Path | None = None  # the KITTI calib.txt whose Tr moved the poses into the lidar frame
        cols = _columns(self.path)
        if cols == 8:
            self.kind = "tum"
            self.stamps, self.poses = read_tum(self.path)
        elif cols == 12:
            self.kind = "kitti"
            self.stamps, self.poses = None, read_kitti_poses(self.path)
        else:
            raise SogmError(f"unknown pose format: {cols} values per row (TUM has 8 't x y z qx qy qz qw', "
                            "KITTI has 12)", self.path)
        if not np.isfinite(self.poses).all():
            raise SogmError("pose file contains NaN or inf", self.path)
        r = self.poses[:, :3, :3]
        err = np.abs(r @ np.swapaxes(r, 1, 2) - np.eye(3)).max(axis=(1, 2))
        if np.any(err > 1e-3):
            raise SogmError(f"row {int(np.argmax(err > 1e-3)) + 1}: rotation is not orthonormal", self.path)

    def describe(self) -> str:
        return f"{self.kind.upper()} {self.path}" + (f", lidar frame by {self.calib}" if self.calib else "")

    def in_lidar_frame(self, calib: Path) -> None:
        """KITTI odometry poses are of the left camera in the first camera frame (y down): with calib.txt's
        Tr (T_camera_lidar) they become Tr^-1 T Tr, the lidar's poses in the first lidar frame (z up), as
        SemanticKITTI reads them."""
        tr = None
        for line in calib.read_text(errors="replace").splitlines():
            if line.startswith("Tr:"):
                vals = line[3:].split()
                if len(vals) != 12:
                    raise SogmError(f"Tr has {len(vals)} values, expected 12 (3x4 row-major)", calib)
                tr = np.eye(4)
                try:
                    tr[:3, :] = np.array(vals, float).reshape(3, 4)
                except ValueError:
                    raise SogmError("Tr is not 12 numbers", calib) from None
        if tr is None:
            raise SogmError("no Tr: row (the lidar-to-camera transform)", calib)
        self.poses = np.linalg.inv(tr) @ self.poses @ tr
        self.calib = calib

    def frames_in_gaps(self, stamps: np.ndarray) -> int:
        """How many frame stamps lie between TUM pose stamps more than POSE_GAP apart (0 for KITTI rows)."""
        if self.kind != "tum" or len(self.stamps) < 2:
            return 0
        k = np.clip(np.searchsorted(self.stamps, stamps), 1, len(self.stamps) - 1)
        return int(np.sum(self.stamps[k] - self.stamps[k - 1] > POSE_GAP))

    def for_frames(self, stamps: np.ndarray, indices: np.ndarray, n_source: int | None = None) -> np.ndarray:
        """(N, 4, 4) poses for frames with these stamps and source indices.

        TUM: interpolated at each stamp; a stamp outside the poses' span -> SogmError.
        KITTI: row `index` for each frame; the file must have one row per source frame.
        """
        if self.kind == "kitti":
            n = len(stamps) if n_source is None else n_source
            if len(self.poses) != n:
                raise SogmError(f"has {len(self.poses)} KITTI pose rows for {n} frames", self.path)
            return self.poses[indices]
        lo, hi = self.stamps[0] - STAMP_TOLERANCE, self.stamps[-1] + STAMP_TOLERANCE
        outside = (stamps < lo) | (stamps > hi)
        if outside.any():
            raise SogmError(f"{int(outside.sum())} of {len(stamps)} frame stamps (e.g. {stamps[outside][0]:.6f}) "
                            f"lie outside the pose stamps {self.stamps[0]:.6f}..{self.stamps[-1]:.6f}", self.path)
        return interpolate_poses(self.stamps, self.poses, stamps)
