"""The `small` propagation of this checkout against the one of a git revision, side by side in one process.

    .venv/bin/python benchmarks/propagation_ab.py [REV] [--repeat 60] [--threads 2]   # REV: default HEAD

Both modules get the same weights (heads drawn non-zero, as in a trained run) and the same inputs, and are
called alternately (each going first in every other pair), so a machine whose speed drifts between runs
(+-20 % here) slows both alike. Prints the largest difference of their logits, each median time and the median
of the paired ratios. oneDNN is off, as sogm.inference.predict runs narrow 2D nets.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sogm.model import SOGMNet, preset


def load_at(rev: str):
    """sogm.model.propagation as it is at git revision `rev` of this checkout."""
    root = Path(__file__).resolve().parents[1]
    for path in ("sogm/model/propagation.py", "sogm/unet2d/propagation.py"):  # before the stage layout: unet2d/
        shown = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=root, capture_output=True, text=True)
        if shown.returncode == 0:
            break
    else:
        raise SystemExit(f"no propagation module at revision {rev}")
    source = shown.stdout
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(source)
    spec = importlib.util.spec_from_file_location("other_propagation", f.name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    Path(f.name).unlink()
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rev", nargs="?", default="HEAD", help="git revision to compare with (default HEAD)")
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
    theirs = load_at(args.rev).Propagation(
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
        for k in range(args.repeat):
            # who goes first alternates
            for module, times in ((theirs, t_theirs), (ours, t_ours))[::1 if k % 2 else -1]:
                t = time.perf_counter()
                module(x, init)
                times.append(time.perf_counter() - t)
    ratio = np.median(np.array(t_ours) / np.array(t_theirs))
    print(f"largest logit difference {diff:.2e} | {args.rev} {1000 * np.median(t_theirs):.1f} ms, this checkout "
          f"{1000 * np.median(t_ours):.1f} ms | paired ratio {ratio:.3f} ({args.repeat} pairs, {args.threads} threads)")


if __name__ == "__main__":
    main()
