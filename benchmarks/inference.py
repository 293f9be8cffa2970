"""SOGM inference latency, broken down into pyramid / 3D / 2D / propagation, for the `small` and `paper` presets.

    .venv/bin/python benchmarks/inference.py [--threads 2] [--repeat 10] [--presets small,paper]

Input: 3 consecutive simulated VLP-32 sweeps (sogm.simulator), merged as at inference time.
Weights are random (latency does not depend on them); BatchNorm is folded as in sogm.inference.predict.Predictor;
neighbour limits are calibrated (90th percentile) on a few windows of the same session, as training does.
Each preset runs traced (the 2D stages as TorchScript, the Predictor's default on the CPU) and eager, alternately.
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

from sogm.inference.predict import STAGES, Predictor, merge_frames
from sogm.model import SOGMConfig, SOGMNet, preset
from sogm.model.kpconv import neighbor_limits_from_data
from sogm.simulator import simulate

TARGETS_MS = {("small", "cpu"): 100.0, ("paper", "cuda"): 30.0}


def load_windows(tmp: str, n_frames: int = 12):
    """Windows of 3 consecutive sweeps and their poses from one simulated session; the last is benchmarked,
    all of them calibrate the neighbour limits (as training does on its samples)."""
    log = simulate(tmp, sessions=1, frames=n_frames, seed=0, preset="vlp32", crowd="MEDIUM", progress=False)
    session = log.sessions()[0]
    frames, poses = [session.read_frame(i) for i in range(n_frames)], session.gt_poses()
    return [(frames[i - 2:i + 1], poses[i - 2:i + 1]) for i in range(2, n_frames, 3)]


def calibrated(cfg: SOGMConfig, windows) -> SOGMConfig:
    b = cfg.backbone
    samples = []
    for frames, poses in windows:
        pts = torch.from_numpy(merge_frames(frames, poses, cfg.grid, b.first_dl)[0])
        samples.append((pts, torch.tensor([len(pts)])))
    limits = neighbor_limits_from_data(samples, b.num_layers, b.first_dl, b.conv_radius, b.neighbor_percentile)
    return cfg.replace(backbone={"neighbor_limits": tuple(limits)})


def bench(cfg, device: str, frames, poses, repeat: int) -> dict:
    """Median latencies of the same weights with the 2D stages traced (the Predictor's default on the CPU) and
    eager, called alternately so that a machine whose speed drifts slows both alike."""
    torch.manual_seed(0)
    net = SOGMNet(cfg)
    traced, eager = Predictor(net, device, trace=True), Predictor(net, device, trace=False)
    for _ in range(2):  # warm-up: allocator, kernel selection, the traces
        traced.predict_frames(frames, poses), eager.predict_frames(frames, poses)
    runs = {"traced": [], "eager": []}
    for k in range(repeat):
        for name, predictor in (("traced", traced), ("eager", eager))[::1 if k % 2 else -1]:
            c0 = time.process_time()
            predictor.predict_frames(frames, poses)
            # CPU time of the process (all threads): steadier than wall time on a shared machine
            runs[name].append({**predictor.last_latency, "cpu": 1000 * (time.process_time() - c0)})
    out = {name: {k: float(np.median([r[k] for r in rs])) for k in rs[0]} for name, rs in runs.items()}
    out["paired"] = float(np.median([t["total"] / e["total"] for t, e in zip(runs["traced"], runs["eager"])]))
    out["setup_s"] = traced.setup_s
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (the small target is for 2 cores)")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--presets", default="small,paper")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        windows = load_windows(tmp)
    frames, poses = windows[-1]
    configs = {name: calibrated(preset(name), windows) for name in args.presets.split(",")}
    n_raw = sum(len(f) for f in frames)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"# SOGM inference latency: {n_raw} raw points in 3 sweeps; torch {torch.__version__}, "
          f"{args.threads} CPU thread(s), load average {load:.2f}"
          + (f", GPU {torch.cuda.get_device_name()}" if "cuda" in devices else ""))
    print(f"{'preset':<7}{'device':<7}{'points':>8}" + "".join(f"{s:>13}" for s in (*STAGES, "total"))
          + f"{'cpu':>11}{'target':>9}{'ratio':>7}")
    results = {}
    for device in devices:
        for name in args.presets.split(","):
            cfg = configs[name]
            print(f"# {name}: neighbour limits {list(cfg.backbone.neighbor_limits)}")
            n_pts = len(merge_frames(frames, poses, cfg.grid, cfg.backbone.first_dl)[0])
            repeat = args.repeat if (name == "small" or device == "cuda") else max(1, args.repeat // 5)
            t0 = time.perf_counter()
            both = bench(cfg, device, frames, poses, repeat)
            results[(name, device)] = both["traced"]
            target = TARGETS_MS.get((name, device))
            for mode in ("traced", "eager"):
                m = both[mode]
                tail = f"{target:>7.0f}ms{m['total'] / target:>7.2f}" if target else f"{'-':>9}{'-':>7}"
                print(f"{name:<7}{device:<7}{n_pts:>8}" + "".join(f"{m[s]:>10.1f} ms" for s in (*STAGES, "total"))
                      + f"{m['cpu']:>8.1f} ms" + tail + f"   {mode}")
            print(f"# {name} on {device}: traced / eager {both['paired']:.3f} (median of {repeat} paired runs); "
                  f"tracing took {both['setup_s']:.1f} s once; {time.perf_counter() - t0:.0f} s in all")
    for device in devices:
        if ("small", device) in results and ("paper", device) in results:
            r = results[("paper", device)]["total"] / results[("small", device)]["total"]
            print(f"paper / small on {device}: {r:.1f}x")


if __name__ == "__main__":
    main()
