"""sogm.model.kpconv of this checkout against the one of a git revision, side by side in one process: the default
pyramid build and the default KP-FCNN forward+backward on the indoor scan of benchmarks/kpconv.py.

    .venv/bin/python benchmarks/kpconv_ab.py [REV] [--repeat 24] [--threads 2]   # REV: default HEAD

Both networks get the same weights and inputs and are called alternately (each going first in every other pair),
so a machine whose speed drifts (+-10 % within minutes here) slows both alike. Prints whether their losses and
gradients agree, each best and median time and the median of the paired ratios (this checkout / REV).
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from kpconv import CONV_RADIUS, FIRST_DL, NUM_LAYERS, indoor_scan

from sogm.core.allocator import retain_freed_memory

ROOT = Path(__file__).resolve().parents[1]


def kpconv_at(path: Path):
    """The sogm.model.kpconv package found under `path` (a fresh import: sogm modules loaded before are dropped)."""
    for name in [n for n in sys.modules if n == "sogm" or n.startswith("sogm.")]:
        del sys.modules[name]
    sys.path.insert(0, str(path))
    try:  # sogm/model/kpconv, or sogm/kpconv in revisions before the stage layout
        name = "sogm.model.kpconv" if (path / "sogm" / "model" / "kpconv").is_dir() else "sogm.kpconv"
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


def paired(fns: dict, repeat: int) -> dict:
    """Seconds per call of each function, called alternately (the order flips every round), after one warm-up."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for i in range(repeat):
        for name in (list(fns) if i % 2 else list(fns)[::-1]):
            t = time.perf_counter()
            fns[name]()
            times[name].append(time.perf_counter() - t)
    return {name: np.array(v) for name, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rev", nargs="?", default="HEAD", help="git revision to compare with (default HEAD)")
    ap.add_argument("--repeat", type=int, default=24)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    retain_freed_memory()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(f"git archive {args.rev} sogm | tar -x -C {tmp}", shell=True, cwd=ROOT, check=True)
        packages = {args.rev: kpconv_at(Path(tmp)), "this checkout": kpconv_at(ROOT)}
    raw = torch.from_numpy(indoor_scan())
    pts, lengths = packages["this checkout"].grid_subsample(raw, torch.tensor([len(raw)]), FIRST_DL)[:2]
    limits = packages["this checkout"].neighbor_limits_from_data([(pts, lengths)], NUM_LAYERS, FIRST_DL, CONV_RADIUS)
    feats = torch.nn.functional.one_hot(torch.arange(len(pts)) % 3, 3).float()
    labels = torch.randint(0, 3, (len(pts),), generator=torch.Generator().manual_seed(0))
    pyramids, nets = {}, {}
    for name, kp in packages.items():
        pyramids[name] = kp.build_pyramid(pts, lengths, NUM_LAYERS, FIRST_DL, CONV_RADIUS, limits)
        torch.manual_seed(0)
        nets[name] = kp.KPFCNN(3, 3)
    same_pyramid = all(torch.equal(a, b) for a, b in zip(*(p.neighbors + p.pools + p.upsamples
                                                            for p in pyramids.values())))

    def forward_backward(name):
        nets[name].zero_grad(set_to_none=True)
        loss = torch.nn.functional.cross_entropy(nets[name](feats, pyramids[name])[1], labels)
        loss.backward()
        return loss

    losses = [forward_backward(name).item() for name in nets]
    grad_diff = max((a.grad - b.grad).abs().max().item()
                    for a, b in zip(*(net.parameters() for net in nets.values())))
    print(f"{len(pts)} layer-0 points, torch {torch.__version__}, {args.threads} threads | same neighbours "
          f"{same_pyramid} | losses {losses[0]:.6f} / {losses[1]:.6f}, largest gradient difference {grad_diff:.2e}")
    build = {name: (lambda kp=kp: kp.build_pyramid(pts, lengths, NUM_LAYERS, FIRST_DL, CONV_RADIUS, limits))
             for name, kp in packages.items()}
    for what, fns in (("build_pyramid", build),
                      ("KP-FCNN forward+backward", {name: (lambda n=name: forward_backward(n)) for name in nets})):
        t = paired(fns, args.repeat)
        ours, theirs = t["this checkout"], t[args.rev]
        print(f"{what}: this checkout best {ours.min() * 1e3:.0f} / median {np.median(ours) * 1e3:.0f} ms | {args.rev} "
              f"{theirs.min() * 1e3:.0f} / {np.median(theirs) * 1e3:.0f} ms | paired ratio "
              f"{np.median(ours / theirs):.3f} (median of {args.repeat})"
              + (f" | {len(pts) / ours.min() / 1e3:.1f} k points/s" if "KP-FCNN" in what else ""))


if __name__ == "__main__":
    main()
