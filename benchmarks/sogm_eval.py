"""SOGM labels, samples and the baselines on a simulated log: timings and dynamic AP, with ratios between peers.

    .venv/bin/python benchmarks/sogm_eval.py --out /tmp/sogm_bench            # simulate 3 x 120 frames, seed 0
    .venv/bin/python benchmarks/sogm_eval.py --log LOG --sessions s02_run     # an existing (annotated) log

Prints: label building ms/frame, sample loading ms/frame, each method's ms/frame, then for every channel the
AP at 1/2/3/4 s and its mean over 0.1-4 s per method, and the ratio of each method's dynamic AP to the static
world's (the peer every forecast must beat). Inputs come from the annotation where the log has one (so the
annotation ceiling is scored too), else from simulator truth; the target is simulator truth.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="an existing log (default: simulate one under --out)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/sogm_bench"))
    ap.add_argument("--sessions", nargs="*", help="held-out sessions to score (default: the last session)")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--n-sessions", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=1, help="score every n-th frame")
    ap.add_argument("--inputs", choices=("auto", "annotation", "gt"), default="auto",
                    help="labels/poses of the inputs (auto: the annotation where the log has one)")
    args = ap.parse_args()

    from sogm.data.log import Log
    from sogm.evaluation.baselines import ConstantVelocity, FutureSOGM, StaticWorld
    from sogm.evaluation.evaluate import evaluate
    from sogm.labels.samples import SOGMDataset
    from sogm.labels.sogm_labels import build_sogm_labels, source_available

    if args.log is None:
        from sogm.simulator import simulate

        log = simulate(args.out / "log", sessions=args.n_sessions, frames=args.frames, seed=args.seed,
                       progress=False)
    else:
        log = Log(args.log)
    sids = args.sessions or log.session_ids()[-1:]
    annotated = all(source_available(log, s, "annotation") for s in sids)
    source = ("annotation" if annotated else "gt") if args.inputs == "auto" else args.inputs
    print(f"machine: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; log {log.root}; sessions {sids}; "
          f"inputs from {source}, target gt")

    n_frames = 0
    t0 = time.perf_counter()
    for sid in sids:
        shutil.rmtree(log.sogm_dir / sid / "gt", ignore_errors=True)
        build_sogm_labels(log, sid, source="gt", progress=False)
        n_frames += len(log.session(sid))
    label_ms = 1000 * (time.perf_counter() - t0) / n_frames
    ds = SOGMDataset([log], source=source, target_source="gt", sessions=sids)
    t0 = time.perf_counter()
    for k in range(0, len(ds), max(1, len(ds) // 20)):
        ds[k]
    item_ms = 1000 * (time.perf_counter() - t0) / len(range(0, len(ds), max(1, len(ds) // 20)))
    methods = {"static": StaticWorld(), "constant_velocity": ConstantVelocity()}
    if annotated:  # the ceiling reads the annotation's own SOGMs, whatever the inputs
        methods["annotation_ceiling"] = FutureSOGM(source="annotation")
    res = evaluate(methods, ds, progress=False, indices=range(0, len(ds), args.every))
    print(f"labels (gt): {label_ms:.0f} ms/frame; sample: {item_ms:.0f} ms/frame; "
          + "; ".join(f"{m}: {v:.0f} ms/frame" for m, v in res["ms_per_frame"].items()))
    print(f"{res['n_frames']} frames scored")
    for ch in ("permanent", "movable", "dynamic"):
        print(f"\n{ch} AP       1 s    2 s    3 s    4 s   mean")
        for m, per in res["methods"].items():
            s = per[ch]["summary"]["ap"]
            print(f"  {m:<20}" + " ".join(f"{s[k]:6.3f}" for k in ("1s", "2s", "3s", "4s", "mean")))
    base = res["methods"]["static"]["dynamic"]["summary"]["ap"]
    print("\ndynamic AP / static world's")
    for m, per in res["methods"].items():
        s = per["dynamic"]["summary"]["ap"]
        print(f"  {m:<20}" + " ".join(f"{s[k] / base[k]:6.2f}" if base[k] and np.isfinite(base[k]) else "   n/a"
                                      for k in ("1s", "2s", "3s", "4s", "mean")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
