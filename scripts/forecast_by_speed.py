"""How a trained run's forecast treats standing and walking people: its motion field and what it keeps.

    .venv/bin/python scripts/forecast_by_speed.py RUN LOG [--sessions ID ...] [--checkpoint last] [--frames 40]

For every cell that is dynamic at t = 0 in the target (simulator truth where the log has it), the target's own
motion over the next second (sogm.model.losses.flow_target, refined) sorts it into a speed class. Per class it prints
the speed of the run's t = 0 motion field there, the forecast at that same cell at t = 0 and `--horizon` (2 s), and how
often the target still holds someone there then. A forecast that tells standing people from walkers keeps the
first and lets the others go; one that keeps both alike ranks walkers' old cells as high as standing people,
and its AP at long horizons cannot beat the present repeated where many people stand (sogm eval's
model_present).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

SPEED_CLASSES = ((0.0, 0.05), (0.05, 0.3), (0.3, 0.7), (0.7, 3.0))  # cells per 0.1 s step (1 = 1.2 m/s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("log")
    ap.add_argument("--sessions", nargs="*", default=None)
    ap.add_argument("--checkpoint", default="last", choices=("best", "last"))
    ap.add_argument("--frames", type=int, default=40, help="evenly spaced frames of the chosen sessions")
    ap.add_argument("--horizon", type=float, default=2.0, help="s ahead at which the kept present is read")
    ap.add_argument("--flow-horizon", type=float, default=1.0, help="s over which the target's motion is read")
    args = ap.parse_args()

    from sogm.evaluation.evaluate import ModelMethod, held_out_dataset
    from sogm.model.batch import collate_sogm
    from sogm.model.losses import flow_target
    from sogm.model.propagation import flow_cells

    method = ModelMethod(args.run, checkpoint=args.checkpoint)
    predictor, b = method.predictor, method.predictor.config.backbone
    if not predictor.config.net2d.advect:
        raise SystemExit("this run's propagation has no motion field (net2d.advect is off)")
    dataset, _, _ = held_out_dataset([args.log], args.sessions, method.grid, b.first_dl)
    picks = np.unique(np.linspace(0, len(dataset) - 1, min(args.frames, len(dataset))).round().astype(int))
    grid = method.grid
    step = min(grid.n_future, max(1, round(args.horizon / grid.dt)))
    flow_steps = min(grid.n_future, max(1, round(args.flow_horizon / grid.dt)))
    later = f"{step * grid.dt:g} s"
    rows = []
    for start in range(0, len(picks), 4):
        samples = [dataset[int(i)] for i in picks[start:start + 4]]
        batch = collate_sogm(samples, num_layers=b.num_layers, first_dl=b.first_dl, conv_radius=b.conv_radius,
                             neighbor_limits=b.neighbor_limits)
        with torch.inference_mode():
            point_features, _ = predictor.model.encode3d(batch["features"], batch["pyramid"])
            state, init, _ = predictor.model.decode2d(point_features, batch["pyramid"], batch["occupancy"])
            speed = flow_cells(state[:, :2]).norm(dim=1)
            dynamic = torch.sigmoid(predictor.model.propagate(state, init))[:, :, -1]
        target = batch["sogm"][:, :, -1]
        true_flow, mask = flow_target(target, batch["future_valid"], flow_steps, 8, refine=3)
        rows.append(torch.stack([true_flow.norm(dim=1)[mask], speed[mask], dynamic[:, 0][mask],
                                 dynamic[:, step][mask], target[:, step][mask].float()], 1))
    r = torch.cat(rows)
    if len(r) == 0:
        raise SystemExit(f"no cell is dynamic at t = 0 with a valid future {flow_steps * grid.dt:g} s later in "
                         f"the {len(picks)} frames picked (short sessions? lower --flow-horizon)")
    print(f"{args.run} ({args.checkpoint}) on {args.log}: {len(picks)} frames, {len(r)} dynamic cells at t = 0")
    print(f"| true speed (cells/step) | cells | true speed median | field speed median | p at t = 0 | p at {later} "
          f"| kept ({later} / 0) | target still there at {later} |")
    print("|---|---|---|---|---|---|---|---|")
    for lo, hi in SPEED_CLASSES:
        s = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if not s.any():
            continue
        c = r[s]
        print(f"| {lo}-{hi} | {len(c)} | {c[:, 0].median():.2f} | {c[:, 1].median():.2f} | {c[:, 2].mean():.3f} "
              f"| {c[:, 3].mean():.3f} | {c[:, 3].mean() / c[:, 2].mean():.2f} | {c[:, 4].mean():.2f} |")


if __name__ == "__main__":
    main()
