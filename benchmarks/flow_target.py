"""How well the motion field's training target (sogm.model.losses.flow_target) reads people's true speed.

    .venv/bin/python benchmarks/flow_target.py LOG [LOG ...] [--steps 4] [--every 7]

The simulator's pedestrian tracks (gt/agents.npz) are drawn as discs on a 0.12 m world grid at t and
t + steps x 0.1 s. Both flow targets are read off that pair, the wide box's centroid shift (flow_refine 0, as
runs before the refinement) and the refined one (mean-shift passes with a person-sized box), and compared, cell
by cell, with the true displacement of the person who covers the cell. Cells are sorted by the true speed into
the classes of scripts/forecast_by_speed.py. The discs have no occlusion, so this isolates what crowding does to
the target from what the lidar does to the labels.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from sogm.data.log import Log
from sogm.model.config import LossConfig
from sogm.model.losses import flow_target
from sogm.viz.log_view import load_agents

CELL, DT = 0.12, 0.1
SPEED_CLASSES = ((0.0, 0.05), (0.05, 0.3), (0.3, 0.7), (0.7, 3.0))  # cells per 0.1 s step


def discs(xy: np.ndarray, radius: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy (H, W) of the discs and which person (column) covers each cell (-1: nobody)."""
    owner = -np.ones(cx.shape, int)
    for n in range(len(xy)):
        owner[(cx - xy[n, 0]) ** 2 + (cy - xy[n, 1]) ** 2 <= radius[n] ** 2] = n
    return owner >= 0, owner


def session_rows(agents, steps: int, every: int, refine: tuple[int, int]) -> np.ndarray:
    """(cells, 3): true speed, wide-box target speed, refined target speed (cells per step)."""
    if not agents.present.any() or len(agents.t) < 2:
        return np.zeros((0, 3))
    lo = agents.xy[agents.present].min(0) - 2.0
    hi = agents.xy[agents.present].max(0) + 2.0
    ys, xs = np.mgrid[0:int((hi[1] - lo[1]) / CELL) + 1, 0:int((hi[0] - lo[0]) / CELL) + 1]
    cx, cy = lo[0] + (xs + 0.5) * CELL, lo[1] + (ys + 0.5) * CELL
    k = int(round(steps * DT / np.median(np.diff(agents.t))))
    valid = torch.ones(1, steps + 1, dtype=torch.bool)
    rows = []
    for i in range(0, len(agents.t) - k, every):
        both = agents.present[i] & agents.present[i + k]
        r = agents.radius[both]
        occ0, owner = discs(agents.xy[i, both], r, cx, cy)
        occk, _ = discs(agents.xy[i + k, both], r, cx, cy)
        dyn = torch.zeros(1, steps + 1, *occ0.shape)
        dyn[0, 0], dyn[0, steps] = torch.from_numpy(occ0), torch.from_numpy(occk)
        wide, mask = flow_target(dyn, valid, steps, LossConfig.flow_window)
        refined, _ = flow_target(dyn, valid, steps, LossConfig.flow_window, *refine)
        m = mask[0].numpy()
        person = owner[m]
        true = (agents.xy[i + k, both][person] - agents.xy[i, both][person]) / CELL / steps
        rows.append(np.column_stack([np.linalg.norm(true, axis=1), wide[0].norm(dim=0).numpy()[m],
                                     refined[0].norm(dim=0).numpy()[m]]))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--steps", type=int, default=LossConfig.flow_steps)
    ap.add_argument("--every", type=int, default=7, help="track samples between two pairs read")
    ap.add_argument("--refine", type=int, default=3, help="mean-shift passes (small's flow_refine)")
    ap.add_argument("--refine-window", type=int, default=LossConfig.flow_refine_window)
    args = ap.parse_args()
    print(f"| log | true speed (cells/step) | cells | true median | wide box (refine 0) | refined ({args.refine} "
          f"passes, {2 * args.refine_window + 1}-cell box) |")
    print("|---|---|---|---|---|---|")
    for path in args.logs:
        log = Log(path)
        parts = [session_rows(a, args.steps, args.every, (args.refine, args.refine_window))
                 for a in (load_agents(s) for s in log.sessions()) if a is not None]
        r = np.concatenate(parts) if parts else np.zeros((0, 3))
        if len(r) == 0:
            print(f"| {path.name} | no pedestrian tracks (gt/agents.npz) | | | | |")
            continue
        for lo, hi in SPEED_CLASSES:
            c = r[(r[:, 0] >= lo) & (r[:, 0] < hi)]
            if len(c):
                print(f"| {path.name} | {lo}-{hi} | {len(c)} | {np.median(c[:, 0]):.2f} | {np.median(c[:, 1]):.2f} "
                      f"| {np.median(c[:, 2]):.2f} |")


if __name__ == "__main__":
    main()
