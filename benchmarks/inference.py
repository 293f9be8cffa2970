"""SOGM inference latency, broken down into pyramid / 3D / 2D / propagation, for the `small` and `paper` presets.

    .venv/bin/python benchmarks/inference.py [--threads 2] [--repeat 10] [--presets small,paper]

Input: 3 consecutive simulated VLP-32 sweeps (sogm.datasets.simulator), merged as at inference time.
Weights are random (latency does not depend on them); BatchNorm is folded as in sogm.predict.Predictor.
Runs on the CPU, and on CUDA too when a GPU is present. Targets (issue 5): small <= 100 ms on 2 CPU cores,
paper <= 30 ms on one GPU.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from sogm.datasets.simulator import simulate
from sogm.predict import STAGES, Predictor, merge_frames
from sogm.unet2d import SOGMNet, preset

TARGETS_MS = {("small", "cpu"): 100.0, ("paper", "cuda"): 30.0}


def load_frames(tmp: str):
    log = simulate(tmp, sessions=1, frames=3, seed=0, preset="vlp32", crowd="MEDIUM", progress=False)
    session = log.sessions()[0]
    return [session.read_frame(i) for i in range(3)], session.gt_poses()


def bench(name: str, device: str, frames, poses, repeat: int) -> dict:
    torch.manual_seed(0)
    predictor = Predictor(SOGMNet(preset(name)), device)
    for _ in range(2):  # warm-up: allocator, kernel selection
        predictor.predict_frames(frames, poses)
    runs = []
    for _ in range(repeat):
        predictor.predict_frames(frames, poses)
        runs.append(predictor.last_latency)
    return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (the small target is for 2 cores)")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--presets", default="small,paper")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        frames, poses = load_frames(tmp)
    n_raw = sum(len(f) for f in frames)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"# SOGM inference latency: {n_raw} raw points in 3 sweeps; torch {torch.__version__}, "
          f"{args.threads} CPU thread(s), load average {load:.2f}"
          + (f", GPU {torch.cuda.get_device_name()}" if "cuda" in devices else ""))
    print(f"{'preset':<7}{'device':<7}{'points':>8}" + "".join(f"{s:>13}" for s in (*STAGES, "total"))
          + f"{'target':>9}{'ratio':>7}")
    results = {}
    for device in devices:
        for name in args.presets.split(","):
            cfg = preset(name)
            n_pts = len(merge_frames(frames, poses, cfg.grid.radius, cfg.backbone.first_dl)[0])
            repeat = args.repeat if (name == "small" or device == "cuda") else max(1, args.repeat // 5)
            t0 = time.perf_counter()
            ms = bench(name, device, frames, poses, repeat)
            results[(name, device)] = ms
            target = TARGETS_MS.get((name, device))
            tail = f"{target:>7.0f}ms{ms['total'] / target:>7.2f}" if target else f"{'-':>9}{'-':>7}"
            print(f"{name:<7}{device:<7}{n_pts:>8}" + "".join(f"{ms[s]:>10.1f} ms" for s in (*STAGES, "total"))
                  + tail + f"   ({repeat} runs, {time.perf_counter() - t0:.0f} s)")
    for device in devices:
        if ("small", device) in results and ("paper", device) in results:
            r = results[("paper", device)]["total"] / results[("small", device)]["total"]
            print(f"paper / small on {device}: {r:.1f}x")


if __name__ == "__main__":
    main()
