"""Annotation quality and speed on simulated logs, against ground truth and DUFOMap.

For every scene (seed x lidar preset x crowd): simulate with true poses written (poses given), annotate,
score every point of every frame against gt/labels; run DUFOMap on the very same deskewed world points
and poses (best of a few settings, by AA); optionally annotate a copy without poses.txt (kiss-icp +
alignment) and report its ATE. Prints a markdown table and writes the figures as JSON.

    python benchmarks/annotation.py --quick          # 1 seed, both presets, MEDIUM, 2 x 40 frames
    python benchmarks/annotation.py                  # 3 seeds, both presets, LOW/MEDIUM/HIGH, 3 x 100 frames
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from sogm.annotate import annotate_log, annotation_labels, annotation_poses
from sogm.annotate.frames import Trajectory, world_points
from sogm.annotate.metrics import Confusion, ate, binary_confusion, sa_da
from sogm.core.classes import Label
from sogm.data.log import Log
from sogm.simulator import simulate

DUFOMAP_SETTINGS = ((0.1, 0.2, 1), (0.1, 0.1, 0))  # (resolution, d_s, d_p)


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (worker processes)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def scene_log(cache: Path, seed: int, preset: str, crowd: str, sessions: int, frames: int) -> Log:
    return simulate(cache / f"{preset}_{crowd}_s{seed}_{sessions}x{frames}", sessions=sessions, frames=frames,
                    seed=seed, preset=preset, crowd=crowd, progress=False, with_poses=True)


def without_poses(log: Log, dst: Path) -> Log:
    """A copy of the log without poses.txt (frames hard-linked, so it costs no disk)."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(log.root / "sessions", dst / "sessions", copy_function=os.link)
    for p in (dst / "sessions").glob("*/poses.txt"):
        p.unlink()
    return Log(dst)


def score_ours(log: Log) -> dict:
    conf = Confusion()
    for s in log.sessions():
        for i in range(len(s)):
            conf.add(s.gt_labels(i), annotation_labels(log, s.id, i))
    return conf.summary()


def run_dufomap(log: Log, setting, threads: int) -> dict:
    """DUFOMap per session: integrate every frame, propagate, then segment every frame."""
    from dufomap import dufomap

    counts = np.zeros(4, np.int64)
    seconds, cpu, frames = 0.0, 0.0, 0
    for s in log.sessions():
        poses = s.poses()
        traj = Trajectory(s.stamps, poses)
        clouds = [world_points(s.read_frame(i), poses[i], traj) for i in range(len(s))]
        t0, c0 = time.perf_counter(), cpu_seconds()
        m = dufomap(*setting, num_threads=threads)
        for i, pw in enumerate(clouds):
            m.run(pw, poses[i], False)
        m.oncePropagateCluster(if_propagate=True, if_cluster=False)
        preds = [np.asarray(m.segment(pw, poses[i], False)) for i, pw in enumerate(clouds)]
        seconds += time.perf_counter() - t0
        cpu += cpu_seconds() - c0
        frames += len(s)
        for i, p in enumerate(preds):
            counts += binary_confusion(s.gt_labels(i) == Label.DYNAMIC, p == 1)
    out = sa_da(*counts)
    out.update(setting=list(setting), ms_per_frame=1e3 * seconds / frames, cpu_ms_per_frame=1e3 * cpu / frames)
    return out


def bench_scene(log: Log, args, estimated: bool) -> dict:
    frames = sum(len(s) for s in log.sessions())
    t0, c0 = time.perf_counter(), cpu_seconds()
    annotate_log(log, workers=args.workers, progress=False, force=True)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    # frames/s on 2 idle cores, from the CPU time actually spent (the shared machine is loaded).
    row = {"frames": frames, "seconds": wall, "frames_per_s": frames / wall, "cpu_ms_per_frame": 1e3 * cpu / frames,
           "frames_per_s_2_idle_cores": 2 * frames / cpu, "ours": score_ours(log)}
    if estimated:
        row["ate"] = ate([annotation_poses(log, s.id) for s in log.sessions()], [s.gt_poses() for s in log.sessions()])
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cache", default="/tmp/sogm_bench_annotation", help="simulated logs are kept here")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--no-estimated", action="store_true", help="skip the kiss-icp runs")
    ap.add_argument("--seeds", type=int, nargs="+")
    ap.add_argument("--crowds", nargs="+")
    ap.add_argument("--presets", nargs="+", default=["vlp32", "os0-64"])
    ap.add_argument("--sessions", type=int)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--estimated-crowds", nargs="+", default=["MEDIUM"],
                    help="crowds whose scenes are also annotated with estimated poses (seed of the first only)")
    args = ap.parse_args()
    if args.quick:
        seeds, crowds, sessions, frames = [0], ["MEDIUM"], 2, 40
    else:
        seeds, crowds, sessions, frames = [0, 1, 2], ["LOW", "MEDIUM", "HIGH"], 3, 100
    seeds, crowds = args.seeds or seeds, args.crowds or crowds
    sessions, frames = args.sessions or sessions, args.frames or frames
    presets = args.presets
    cache = Path(args.cache)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"# annotation benchmark ({'quick' if args.quick else 'full'}), {sessions} sessions x {frames} frames, "
          f"workers {args.workers}; load: {load}")
    rows = []
    for preset in presets:
        for crowd in crowds:
            for seed in seeds:
                log = scene_log(cache, seed, preset, crowd, sessions, frames)
                row = {"preset": preset, "crowd": crowd, "seed": seed, "given": bench_scene(log, args, False)}
                best = max((run_dufomap(log, st, args.workers) for st in DUFOMAP_SETTINGS), key=lambda d: d["AA"])
                row["dufomap"] = best
                # Estimated poses on a subset in the full run (kiss-icp costs ~10x the annotation itself).
                if not args.no_estimated and crowd in args.estimated_crowds and seed == seeds[0]:
                    est = without_poses(log, cache / "estimated" / log.root.name)
                    row["estimated"] = bench_scene(est, args, True)
                rows.append(row)
                print_row(row)
                if args.json:
                    Path(args.json).write_text(json.dumps(rows, indent=1))
    print_table(rows)


def _f(v, d=1):
    return f"{v:.{d}f}"


def print_row(r: dict) -> None:
    g, d = r["given"], r["dufomap"]
    o = g["ours"]
    print(f"{r['preset']} {r['crowd']} seed {r['seed']}: mIoU {o['miou']:.3f} AA {o['AA']:.1f} "
          f"(DUFOMap {d['AA']:.1f}) unc {100 * o['uncertain_share']:.2f}% {g['frames_per_s']:.1f} frames/s "
          f"({g['frames_per_s_2_idle_cores']:.1f} on 2 idle cores)", flush=True)


def print_table(rows: list[dict]) -> None:
    print("\n| preset | crowd | seed | ground IoU | perm. IoU | movable IoU | dynamic P / R / IoU | mIoU | uncertain % "
          "| SA / DA / AA / HA (ours) | SA / DA / AA / HA (DUFOMap, setting) | AA ratio "
          "| ours: frames/s wall / CPU ms per frame / frames/s on 2 idle cores | DUFOMap: ms/frame wall / CPU "
          "| est. poses: mIoU / AA / ATE m |")
    print("|" + "---|" * 16)
    for r in rows:
        g, d = r["given"], r["dufomap"]
        o = g["ours"]
        est = r.get("estimated")
        est_s = (f"{est['ours']['miou']:.3f} / {est['ours']['AA']:.1f} / {est['ate']['ate_rmse']:.2f}"
                 if est else "-")
        dy = o["dynamic"]
        print(f"| {r['preset']} | {r['crowd']} | {r['seed']} | {o['ground']['iou']:.3f} | {o['permanent']['iou']:.3f} "
              f"| {o['movable']['iou']:.3f} | {dy['precision']:.3f} / {dy['recall']:.3f} / {dy['iou']:.3f} "
              f"| {o['miou']:.3f} | {100 * o['uncertain_share']:.2f} "
              f"| {_f(o['SA'])} / {_f(o['DA'])} / {_f(o['AA'])} / {_f(o['HA'])} "
              f"| {_f(d['SA'])} / {_f(d['DA'])} / {_f(d['AA'])} / {_f(d['HA'])} ({', '.join(map(str, d['setting']))}) "
              f"| {o['AA'] / max(d['AA'], 1e-9):.2f} "
              f"| {g['frames_per_s']:.1f} / {g['cpu_ms_per_frame']:.0f} / {g['frames_per_s_2_idle_cores']:.1f} "
              f"| {d['ms_per_frame']:.0f} / {d['cpu_ms_per_frame']:.0f} | {est_s} |")


if __name__ == "__main__":
    main()
