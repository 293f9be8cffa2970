"""A PNG overview of a session: top-down points coloured by label plus the robot trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.classes import LABEL_COLORS, LABEL_NAMES
from sogm.core.io import atomic_path
from sogm.data.log import Log
from sogm.viz.log_view import frame_labels, session_poses

MAX_PIXELS = 1200  # longest image side
# Drawing order: ground underneath, people on top (255 = no label).
_DRAW_ORDER = (1, 0, 255, 2, 3, 4)


def _colour_table() -> np.ndarray:
    lut = np.full((256, 3), 0.75)
    for k, c in LABEL_COLORS.items():
        lut[int(k)] = np.array(c) / 255.0
    return lut


def _rasterise(xy: np.ndarray, labels: np.ndarray, resolution: float = 0.05) -> tuple[np.ndarray, list[float]]:
    """Top-down RGB image (H, W, 3) of labelled points, white where empty, and its extent in metres."""
    lo, hi = xy.min(0) - 0.5, xy.max(0) + 0.5
    res = max(resolution, float((hi - lo).max()) / MAX_PIXELS)
    size = np.ceil((hi - lo) / res).astype(int) + 1
    ij = ((xy - lo) / res).astype(int)
    image = np.ones((size[1], size[0], 3))
    lut = _colour_table()
    for k in _DRAW_ORDER:  # later classes paint over earlier ones
        m = labels == k
        image[ij[m, 1], ij[m, 0]] = lut[k]
    return image, [lo[0], lo[0] + size[0] * res, lo[1], lo[1] + size[1] * res]


def _short(path: str, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return path


def overview_png(log: Log | str | Path, out_png: str | Path, session_id: str | None = None,
                 max_frames: int = 50) -> Path:
    """Write a top-down map of one session (default: the map session) to `out_png`, atomically.

    Points of up to `max_frames` evenly spaced frames go to the world frame (same poses as the
    viewer) and are rasterised at 5 cm (coarser for large maps) coloured by annotation, else gt
    labels (grey without labels). Returns the PNG path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = log if isinstance(log, Log) else Log(log)
    session = log.session(session_id) if session_id else log.map_session()
    n = len(session)
    idx = np.unique(np.linspace(0, n - 1, min(max_frames, n)).round().astype(int))
    poses = session_poses(log, session)
    xy, labels = [], []
    for i in idx:
        f = session.read_frame(int(i))
        T = poses.poses[i]
        w = f.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        ann, gt = frame_labels(log, session, int(i), len(f))
        lab = ann if ann is not None else gt
        xy.append(w[:, :2])
        labels.append(np.full(len(f), 255, np.uint8) if lab is None else lab)
    xy, labels = np.concatenate(xy), np.concatenate(labels)
    image, extent = _rasterise(xy, labels)
    lut = _colour_table()

    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    ax.imshow(image, extent=extent, origin="lower", interpolation="nearest")
    traj = poses.poses[:, :2, 3]
    ax.plot(traj[:, 0], traj[:, 1], color="orange", lw=1.5, label="robot")
    ax.plot(traj[:1, 0], traj[:1, 1], "o", color="orange", ms=5)
    for k in np.unique(labels):
        if k in LABEL_NAMES:
            ax.plot([], [], "s", color=lut[k], label=LABEL_NAMES[int(k)])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"session {session.id}: {len(idx)} of {n} frames, poses: {_short(poses.source, log.root)}")
    ax.legend(loc="upper right", fontsize=8, markerscale=2)
    fig.tight_layout()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return out_png
