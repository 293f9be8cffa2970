"""Annotation quality and speed on simulated logs, against ground truth and DUFOMap.

For every scene (seed x lidar preset x crowd): simulate with true poses written (poses given), annotate,
score every point of every frame against gt/labels; run DUFOMap on the very same deskewed world points
and poses (best of a few settings, by AA); optionally annotate a copy without poses.txt (kiss-icp +
alignment) and report its ATE. Prints a markdown table and writes the figures as JSON.

    python benchmarks/annotation.py --quick          # 1 seed, both presets, MEDIUM, 2 x 40 frames
    python benchmarks/annotation.py                  # 3 seeds, both presets, LOW/MEDIUM/HIGH, 3 x 100 frames
    python benchmarks/annotation.py --conditions     # conditions of real recordings (CONDITIONS), 2 x 40 frames

--conditions simulates each condition of real recordings (xyz-only sweeps, ground removed upstream, a cropped range,
a fixed sensor, a robot that parks, a sparse 16-beam sensor, a non-repetitive solid-state sensor, 5 and 20 Hz, a
64-beam lidar on a car in a street with parked and moving cars, and the issue's recording: a fixed lidar, xyz only,
ground removed) and prints, per case, ours and DUFOMap's best setting side by side: AA, the movers' points labelled
dynamic (DA), the static points labelled dynamic, and frames/s; and ours' uncertain share, ground IoU and mIoU.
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
from sogm.data import annotation as out
from sogm.data.log import Log
from sogm.simulator import simulate
from sogm.simulator.lidar import get_preset

DUFOMAP_SETTINGS = ((0.1, 0.2, 1), (0.1, 0.1, 0))  # (resolution, d_s, d_p)
# Conditions of real recordings: name -> (lidar preset, sogm.simulator.simulate options)
CONDITIONS = {
    "default (vlp32, ring + time)": ("vlp32", {}),
    "xyz only (deskewed)": ("vlp32", {"fields": "xyz"}),
    "ground removed": ("vlp32", {"ground": False}),
    "cropped at 8 m": ("vlp32", {"crop": 8.0}),
    "fixed sensor": ("vlp32", {"fixed": True}),
    "parks half the session": ("vlp32", {"park": True}),
    "sparse 16-beam": ("sparse16", {}),
    "solid-state, non-repetitive (Mid-360-like)": ("mid360", {}),
    "solid-state, xyz only": ("mid360", {"fields": "xyz"}),
    # 1.7 m up on a car driving a street crossing at 5-9 m/s, parked and moving cars (LOW: a street's free area
    # is 20-25 times a room's, so MEDIUM would put 100+ people in it)
    "car-mounted 64-beam, street": ("hdl64", {"layout": "street", "crowd": "LOW"}),
    "5 Hz": ("vlp32", {"rate_hz": 5.0}),
    "20 Hz": ("vlp32", {"rate_hz": 20.0}),
    "fixed, xyz, no ground (the issue's)": ("vlp32", {"fixed": True, "fields": "xyz", "ground": False}),
    "fixed sparse16, xyz, no ground": ("sparse16", {"fixed": True, "fields": "xyz", "ground": False}),
}


def cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (worker processes)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def scene_log(cache: Path, seed: int, preset: str, crowd: str, sessions: int, frames: int, **options) -> Log:
    tag = "".join(f"_{k}-{v}" for k, v in sorted(options.items()))
    return simulate(cache / f"{preset}_{crowd}_s{seed}_{sessions}x{frames}{tag}", sessions=sessions, frames=frames,
                    seed=seed, preset=preset, crowd=crowd, progress=False, with_poses=True, **options)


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
    seconds, cpu, frames, read_cpu = 0.0, 0.0, 0, 0.0
    for s in log.sessions():
        c0 = cpu_seconds()
        poses = s.poses()
        traj = Trajectory(s.stamps, poses)
        clouds = [world_points(s.read_frame(i), poses[i], traj) for i in range(len(s))]
        read_cpu += cpu_seconds() - c0  # reading and deskewing the frames, which ours counts and this does not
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
    out.update(setting=list(setting), ms_per_frame=1e3 * seconds / frames, cpu_ms_per_frame=1e3 * cpu / frames,
               read_cpu_ms_per_frame=1e3 * read_cpu / frames)
    return out


def bench_scene(log: Log, args, estimated: bool) -> dict:
    frames = sum(len(s) for s in log.sessions())
    shutil.rmtree(log.annotation_dir, ignore_errors=True)  # what force=True does, outside the timing
    t0, c0 = time.perf_counter(), cpu_seconds()
    annotate_log(log, workers=args.workers, progress=False)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    # frames/s on 2 idle cores, from the CPU time actually spent (the shared machine is loaded).
    row = {"frames": frames, "seconds": wall, "frames_per_s": frames / wall, "cpu_ms_per_frame": 1e3 * cpu / frames,
           "frames_per_s_2_idle_cores": 2 * frames / cpu, "ours": score_ours(log)}
    if estimated:
        row["ate"] = ate([annotation_poses(log, s.id) for s in log.sessions()], [s.gt_poses() for s in log.sessions()])
    return row


def sensor_summary(log: Log) -> str:
    """How the annotation modelled the sensor (report.json's sensor block), in a few words."""
    sensor = out.read_report(log, log.session_ids()[-1]).get("sensor", {})
    rows = f"{sensor.get('n_rings', '?')} rows x {sensor.get('n_azimuth', '?')}"
    return f"{sensor.get('rows_from', 'rings')}: {rows} ({sensor.get('azimuth_step_deg', 0):.2f} deg)"


def condition_row(name: str, preset: str, options: dict, args, cache: Path) -> dict:
    """One case: simulate (sessions of args.seconds, whatever the lidar's rate), annotate, DUFOMap's best setting."""
    rate = options.get("rate_hz") or get_preset(preset).rate_hz
    options = dict(options)
    crowd = options.pop("crowd", args.crowds[0] if args.crowds else "MEDIUM")
    log = scene_log(cache, args.seeds[0] if args.seeds else 0, preset, crowd, args.sessions or 2,
                    int(round(args.seconds * rate)), **options)
    ours = bench_scene(log, args, False)
    duf = max((run_dufomap(log, st, args.dufomap_threads) for st in DUFOMAP_SETTINGS), key=lambda d: d["AA"])
    points = np.mean([len(s.read_frame(i)) for s in log.sessions() for i in range(0, len(s), 10)])
    o = ours["ours"]
    row = {"case": name, "preset": preset, "options": options, "points_per_sweep": float(points),
           "sensor": sensor_summary(log), "ours": {"AA": o["AA"], "DA": o["DA"], "static_fp": 100 - o["SA"],
                                                  "uncertain_pct": 100 * o["uncertain_share"],
                                                  "ground_iou": o["ground"]["iou"], "miou": o["miou"],
                                                  "frames_per_s": ours["frames_per_s"],
                                                  "cpu_ms_per_frame": ours["cpu_ms_per_frame"]},
           "dufomap": {"AA": duf["AA"], "DA": duf["DA"], "static_fp": 100 - duf["SA"],
                       "frames_per_s": 1e3 / duf["ms_per_frame"], "cpu_ms_per_frame": duf["cpu_ms_per_frame"],
                       "read_cpu_ms_per_frame": duf["read_cpu_ms_per_frame"], "setting": duf["setting"]}}
    fixed = options.get("fixed", False)
    # speed on the CPU time each spent (the machine may be shared): ours end to end, from reading the frames to
    # writing the labels; DUFOMap's integration and segmentation of frames already read and deskewed
    row["quality_met"] = bool(o["AA"] >= max(duf["AA"], 85.0)
                              and (not fixed or (o["DA"] >= 80 and 100 - o["SA"] <= 2)))
    row["speed_met"] = bool(ours["cpu_ms_per_frame"] <= duf["cpu_ms_per_frame"])
    return row


def run_conditions(args, cache: Path) -> None:
    cases = [c for c in CONDITIONS if not args.cases or any(k.lower() in c.lower() for k in args.cases)]
    print(f"# annotation under real-recording conditions, {args.sessions or 2} sessions x {args.seconds:g} s, "
          f"{args.crowds[0] if args.crowds else 'MEDIUM'} crowd, poses given, workers {args.workers}, DUFOMap threads "
          f"{args.dufomap_threads}; load: "
          f"{subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    rows = []
    for name in cases:
        preset, options = CONDITIONS[name]
        rows.append(condition_row(name, preset, options, args, cache))
        r = rows[-1]
        print(f"{name}: AA {r['ours']['AA']:.1f} vs DUFOMap {r['dufomap']['AA']:.1f}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
    print("\n| case | points / sweep | sensor model (ours) | AA ours / DUFOMap | people dynamic % ours / DUFOMap "
          "| static dynamic % ours / DUFOMap | uncertain % | ground IoU | mIoU | frames/s wall ours / DUFOMap "
          "| CPU ms per frame ours / DUFOMap (+ reading and deskewing the frames) | DUFOMap setting "
          "| AA >= DUFOMap's and 85 (fixed: people >= 80 %, static <= 2 %) | CPU per frame <= DUFOMap's |")
    print("|" + "---|" * 14)
    for r in rows:
        o, d = r["ours"], r["dufomap"]
        print(f"| {r['case']} | {r['points_per_sweep']:.0f} | {r['sensor']} | {o['AA']:.1f} / {d['AA']:.1f} "
              f"| {o['DA']:.1f} / {d['DA']:.1f} | {o['static_fp']:.2f} / {d['static_fp']:.2f} "
              f"| {o['uncertain_pct']:.2f} | {o['ground_iou']:.3f} | {o['miou']:.3f} "
              f"| {o['frames_per_s']:.1f} / {d['frames_per_s']:.1f} | {o['cpu_ms_per_frame']:.0f} / "
              f"{d['cpu_ms_per_frame']:.0f} ({d['cpu_ms_per_frame'] + d['read_cpu_ms_per_frame']:.0f}) "
              f"| {', '.join(map(str, d['setting']))} | {'yes' if r['quality_met'] else 'no'} "
              f"| {'yes' if r['speed_met'] else 'no'} |")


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
    ap.add_argument("--conditions", action="store_true",
                    help="the conditions of real recordings (CONDITIONS) instead of the preset x crowd grid")
    ap.add_argument("--cases", nargs="+", help="with --conditions: only the cases whose name holds one of these")
    ap.add_argument("--seconds", type=float, default=4.0,
                    help="with --conditions: seconds per session (frames = seconds x the lidar's rate)")
    ap.add_argument("--dufomap-threads", type=int, default=2)
    args = ap.parse_args()
    if args.conditions:
        run_conditions(args, Path(args.cache) / "conditions")
        return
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
