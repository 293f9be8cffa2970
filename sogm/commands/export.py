"""`sogm export RUN OUT.pt [--about FILE]`: a run's best weights as one small file to share or ship.

The file holds the weight average (or the live weights), the run's config and step, and what --about (a JSON
file) says of them; it loads with torch.load(weights_only=True) and is what `sogm run --weights FILE` takes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sogm.core.errors import SogmError
from sogm.training.checkpoint import export_weights


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="a run folder (config.json, checkpoints/best.pt)")
    p.add_argument("out", type=Path, help="the weights file to write (.pt)")
    p.add_argument("--about", type=Path, metavar="FILE",
                   help="JSON kept in the file: where the weights come from and how they score")


def run(args: argparse.Namespace) -> int:
    about = None
    if args.about is not None:
        try:
            about = json.loads(args.about.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SogmError(f"cannot read --about: {e}", args.about) from None
    info = export_weights(args.run, args.out, about)
    print(f"wrote {args.out}: {info['tensors']} tensors of step {info['global_step']} from {info['from']}")
    return 0
