"""Where a run's gradient goes: per-module gradient norms of a checkpoint over its own training batches.

    .venv/bin/python benchmarks/grad_norms.py RUN [--checkpoint best.pt] [--batches 16] [--seed 0]

Loads RUN's config, training sessions and the checkpoint's live weights (not the average), draws `--batches`
augmented batches of the run's batch size from its training frames, and prints per batch the loss, the
gradient norm (what `train/grad_norm` logs before the clip) and the three module groups that carry most of
it, then the median, the maximum and how many batches exceed 10x the run's clip. A healthy run stays within a
few times the clip; norms that jump by orders of magnitude from batch to batch point at an exploding path
(the propagation through its own sampling positions did that in runB1; see RESULTS.md).
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best.pt", help="a file in RUN/checkpoints (default best.pt)")
    ap.add_argument("--batches", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="which frames and augmentations are drawn")
    args = ap.parse_args()
    import torch
    from torch.utils.data import DataLoader, Subset

    from sogm.labels.samples import AugmentConfig, SOGMDataset
    from sogm.model import SOGMConfig, SOGMLoss, SOGMNet
    from sogm.model.batch import collate_for
    from sogm.training.checkpoint import load_checkpoint
    from sogm.training.step import forward_loss, loss_generator

    config = SOGMConfig.from_dict(json.loads((args.run / "config.json").read_text()))
    meta = json.loads((args.run / "run.json").read_text())
    t = config.train
    cpu = torch.device("cpu")
    ds = SOGMDataset(meta["logs"], augment=t.augment, sessions=meta["train_sessions"],
                     augment_config=AugmentConfig(track_dropout=t.track_dropout), source=meta["source"],
                     grid=config.grid, seed=args.seed, input_dl=config.backbone.first_dl)
    model = SOGMNet(config)
    model.load_state_dict(load_checkpoint(args.run / "checkpoints" / args.checkpoint, cpu)["model"])
    model.train()  # as in training: batch statistics
    loss_fn = SOGMLoss(config.loss)
    order = torch.randperm(len(ds), generator=torch.Generator().manual_seed(args.seed))
    loader = DataLoader(Subset(ds, order[: args.batches * t.batch_size].tolist()), batch_size=t.batch_size,
                        collate_fn=collate_for(config))
    norms = []
    for i, batch in enumerate(loader):
        terms = forward_loss(model, loss_fn, batch, (False, torch.float32), loss_generator(args.seed, i, 0, cpu))
        model.zero_grad(set_to_none=True)
        terms["total"].backward()
        groups = collections.defaultdict(float)
        for name, p in model.named_parameters():
            if p.grad is not None:
                groups[".".join(name.split(".")[:2])] += float(p.grad.norm()) ** 2
        norm = sum(groups.values()) ** 0.5
        norms.append(norm)
        top = sorted(groups.items(), key=lambda kv: -kv[1])[:3]
        print(f"batch {i:3d}  loss {terms['total'].item():6.2f}  grad norm {norm:12.1f}  "
              + "  ".join(f"{k} {v ** 0.5:.1f}" for k, v in top), flush=True)
    over = sum(n > 10 * t.grad_clip for n in norms)
    print(f"{args.run.name} {args.checkpoint}: grad norm median {statistics.median(norms):.1f}, max {max(norms):.1f}, "
          f"{over}/{len(norms)} batches above 10x the clip ({t.grad_clip:g})")


if __name__ == "__main__":
    main()
