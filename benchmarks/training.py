"""Training throughput of the `small` preset on this machine's CPU: one process on all threads against
`sogm train --processes N` (N one-thread-share DistributedDataParallel processes), side by side.

    .venv/bin/python benchmarks/training.py [--steps 60] [--processes 2] [--rounds 2]

A simulated world (2 sessions x 60 frames, simulator-truth labels) is trained for --steps steps per launch,
alternating the two launchers --rounds times so that a noisy machine slows both alike. Samples per second are
read off metrics.jsonl between the 10th and the last step (start-up, neighbour calibration and the first steps
excluded; the epoch is longer than the run, so no validation falls inside). Each process keeps its own batch
(2), so N processes train N x 2 samples per step.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def samples_per_second(run: Path, batch: int, world: int) -> float:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if "train/total" in r]
    first, last = train[0], train[-1]  # log_every 10: the first row is step 10
    return (last["step"] - first["step"]) * batch * world / (last["time_s"] - first["time_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    sogm = [sys.executable, "-m", "sogm.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log"
        subprocess.run([*sogm, "simulate", "--out", str(log), "--sessions", "2", "--frames", "60", "--seed", "0",
                        "--crowd", "MEDIUM", "--quiet"], check=True)
        subprocess.run([*sogm, "sogm-labels", str(log), "--source", "gt"], check=True, capture_output=True)
        common = [str(log), "--preset", "small", "--source", "gt", "--max-steps", str(args.steps),
                  "--steps-per-epoch", str(args.steps + 10), "--seed", "0", "--workers", "1", "--no-progress",
                  "--device", "cpu"]
        launchers = {f"1 process, {cores} threads": ([], 1), f"--processes {args.processes}": (
            ["--processes", str(args.processes)], args.processes)}
        rates = {name: [] for name in launchers}
        for r in range(args.rounds):
            for name, (extra, world) in launchers.items():
                run = Path(tmp) / f"run_{r}_{world}"
                env = {**os.environ, "OMP_NUM_THREADS": str(cores)}
                subprocess.run([*sogm, "train", *common, "--out", str(run), *extra], env=env, check=True,
                               capture_output=True)
                rates[name].append(samples_per_second(run, 2, world))
                print(f"round {r + 1}: {name}: {rates[name][-1]:.2f} samples/s", flush=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    (a, ra), (b, rb) = rates.items()
    print(f"# small preset training, {cores} CPU cores, {args.steps} steps per launch, load {load:.1f}")
    print(f"{a}: {np.median(ra):.2f} samples/s | {b}: {np.median(rb):.2f} samples/s | ratio "
          f"{np.median(rb) / np.median(ra):.2f} (per round: "
          + ", ".join(f"{y / x:.2f}" for x, y in zip(ra, rb)) + ")")


if __name__ == "__main__":
    main()
