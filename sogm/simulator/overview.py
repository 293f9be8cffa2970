"""A PNG overview of a simulated log: per session, the static world from above, the robot's path,
pedestrian tracks and a few sweeps placed with their true poses, coloured by ground-truth label."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sogm.core.classes import LABEL_COLORS
from sogm.core.errors import SogmError
from sogm.core.io import atomic_path
from sogm.data.log import Log
from sogm.simulator.world import World


def overview_png(log: Log | str | Path, out: str | Path, sweeps_per_session: int = 4, dpi: int = 80) -> Path:
    """Write the overview of every simulated session of `log` to `out` (PNG); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = log if isinstance(log, Log) else Log(log)
    sessions = [s for s in log.sessions() if (s.root / "gt" / "world.json").exists()]
    if not sessions:
        raise SogmError("no simulated session (gt/world.json) in this log", log.root)
    colors = np.zeros((5, 3))
    for k, c in LABEL_COLORS.items():
        colors[int(k)] = np.array(c) / 255.0
    fig, axes = plt.subplots(1, len(sessions), figsize=(7 * len(sessions), 6), squeeze=False)
    for ax, s in zip(axes[0], sessions):
        world = World.load(s.root / "gt" / "world.json")
        occ, origin = world.occupancy(0.1)
        extent = [origin[0] - 0.05, origin[0] - 0.05 + 0.1 * occ.shape[1],
                  origin[1] - 0.05, origin[1] - 0.05 + 0.1 * occ.shape[0]]
        ax.imshow(occ, origin="lower", extent=extent, cmap="Greys", alpha=0.35, interpolation="nearest")
        poses = s.gt_poses()
        for i in np.linspace(0, len(s) - 1, min(sweeps_per_session, len(s))).astype(int):
            f, lab = s.read_frame(i), s.gt_labels(i)
            p = f.points @ poses[i, :3, :3].T + poses[i, :3, 3]
            m = (p[:, 2] > 0.05) & (p[:, 2] < 2.0)  # ground and ceiling would hide the rest
            ax.scatter(p[m, 0], p[m, 1], s=0.3, c=colors[lab[m]], linewidths=0)
        agents = np.load(s.root / "gt" / "agents.npz")
        for a in range(agents["xy"].shape[1]):
            ax.plot(agents["xy"][:, a, 0], agents["xy"][:, a, 1], color=colors[4], lw=0.7, alpha=0.7)
        ax.plot(poses[:, 0, 3], poses[:, 1, 3], color="black", lw=2)
        ax.plot(poses[0, 0, 3], poses[0, 1, 3], "k*", ms=10)
        ax.set_title(f"{s.id}: {world.layout}, {agents['xy'].shape[1]} people, {len(s)} sweeps")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return out
