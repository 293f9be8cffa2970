"""Which tracker forecast the network's blend starts from (net2d.tracker_prior), on validation worlds.

Dynamic AP at 0.5, 1, 2, 3 and 4 s against simulator truth of two candidate priors, beside the tracker baseline
(sogm.evaluation.baselines.TrackedVelocity: the annotation's dynamic points moved at their tracked velocity):

    moving cells   the cells the tracked velocity grids say move, carried on at that velocity: what the grids
                   alone forecast (standing people are not in them)
    present moved  the annotation's present (the t = 0 dynamic cells, blurred as the baseline) carried on at the
                   tracked velocity, still cells beside moving ones taking their mean velocity
                   (sogm.model.tracker_prior.tracker_forecast): what the blend does with the network's own present

    .venv/bin/python benchmarks/tracker_prior_ab.py DATA/heldout/logD [--session s01_run] [--every 6]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from sogm.core.classes import Label
from sogm.core.grid import GridConfig
from sogm.evaluation.baselines import TrackedVelocity, _blur, occupancy
from sogm.evaluation.evaluate import evaluate
from sogm.labels.samples import SOGMDataset
from sogm.model.propagation import splat
from sogm.model.tracker_prior import MOVING_SPEED, tracker_forecast

GRID = dataclasses.replace(GridConfig(), track_velocity=True)


def velocity(sample) -> torch.Tensor:
    return torch.as_tensor(sample["occupancy"][-2:]).float()[None]  # (1, 2, H, W) m/s


def dynamic_only(forecast: torch.Tensor) -> torch.Tensor:
    """(B, 41, H, W) -> (B, 41, 3, H, W) with the static channels empty (only the dynamic one is scored)."""
    out = torch.zeros(*forecast.shape[:2], 3, *forecast.shape[2:])
    out[:, :, 2] = forecast
    return out


def moving_cells(samples) -> torch.Tensor:
    out = []
    for s in samples:
        v = velocity(s)
        moving = (torch.hypot(v[:, 0], v[:, 1]) > MOVING_SPEED).float()[:, None]
        steps = [splat(moving, k * v * (GRID.dt / GRID.dl)) for k in range(GRID.n_steps)]
        out.append(torch.cat(steps, 1).clamp(max=1.0))
    return dynamic_only(torch.cat(out))


def present_moved(samples) -> torch.Tensor:
    out = []
    for s in samples:
        pts, frame, lab = s["points"].numpy(), s["features"].numpy().argmax(1), s["labels3d"].numpy()
        now = (lab == Label.DYNAMIC) & (frame == GRID.n_input_frames - 1)
        present = torch.from_numpy(_blur(occupancy(pts[now, :2], GRID), 0.5))[None, None]
        out.append(tracker_forecast(present, velocity(s), GRID.n_steps, GRID.dt, GRID.dl))
    return dynamic_only(torch.cat(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", help="validation logs (annotated, with gt/)")
    ap.add_argument("--session", default="s01_run")
    ap.add_argument("--every", type=int, default=6, help="score every n-th frame")
    args = ap.parse_args()
    ds = SOGMDataset(args.logs, source="annotation", target_source="gt", grid=GRID, sessions=[args.session],
                     input_dl=0.3)
    res = evaluate({"tracker": TrackedVelocity(GRID), "moving cells": moving_cells, "present moved": present_moved},
                   ds, indices=range(0, len(ds), args.every), block_s=None, progress=False)
    print(f"dynamic AP, {res['n_frames']} frames of {args.session}: method | 0.5 s | 1 s | 2 s | 3 s | 4 s")
    for name, r in res["methods"].items():
        ap_ = np.asarray(r["dynamic"]["ap"], dtype=float)
        print(f"  {name:14s}", " ".join(f"{ap_[k]:.3f}" for k in (5, 10, 20, 30, 40)))


if __name__ == "__main__":
    main()
