"""The `small` propagation of this checkout against another checkout's, side by side in one process.

    git worktree add /tmp/old REV
    .venv/bin/python benchmarks/propagation_ab.py /tmp/old [--repeat 60] [--threads 2]

Both modules get the same weights (heads drawn non-zero, as in a trained run) and the same inputs, and are
called alternately, so a machine whose speed drifts between runs (+-20 % here) slows both alike. Prints the
largest difference of their logits, each median time and the median of the paired ratios. oneDNN is off, as
sogm.predict runs narrow 2D nets.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import numpy as np
import torch

from sogm.unet2d import SOGMNet, preset


def load_other(root: Path):
    path = root / "sogm" / "unet2d" / "propagation.py"
    spec = importlib.util.spec_from_file_location("other_propagation", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("other", type=Path, help="root of the other checkout")
    ap.add_argument("--repeat", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.backends.mkldnn.enabled = False
    cfg = preset("small")
    n2 = cfg.net2d
    ours = SOGMNet(cfg).eval().propagation
    torch.manual_seed(0)
    for head in ours.heads:
        torch.nn.init.normal_(head.weight, std=0.1)
        torch.nn.init.normal_(head.bias, std=0.1)
    theirs = load_other(args.other).Propagation(
        n2.prop_channels, cfg.grid.n_future, n2.prop_blocks, shared=n2.shared_propagation, ratio=n2.bottleneck_ratio,
        norm=n2.norm, advect=n2.advect, state_stride=n2.prop_stride, keep_present=n2.keep_present,
        keep_by_speed=n2.keep_by_speed).eval()
    theirs.load_state_dict(ours.state_dict())
    x = torch.randn(1, n2.prop_channels + 3, cfg.grid.size, cfg.grid.size) * 0.3
    init = torch.randn(1, 3, cfg.grid.size, cfg.grid.size)
    t_ours, t_theirs = [], []
    with torch.inference_mode():
        diff = float((ours(x, init) - theirs(x, init)).abs().max())
        for _ in range(5):
            ours(x, init), theirs(x, init)
        for _ in range(args.repeat):
            t = time.perf_counter()
            theirs(x, init)
            t_theirs.append(time.perf_counter() - t)
            t = time.perf_counter()
            ours(x, init)
            t_ours.append(time.perf_counter() - t)
    ratio = np.median(np.array(t_ours) / np.array(t_theirs))
    print(f"largest logit difference {diff:.2e} | other {1000 * np.median(t_theirs):.1f} ms, this checkout "
          f"{1000 * np.median(t_ours):.1f} ms | paired ratio {ratio:.3f} ({args.repeat} pairs, {args.threads} threads)")


if __name__ == "__main__":
    main()
