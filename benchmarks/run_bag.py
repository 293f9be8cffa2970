"""`sogm run` on a 300-frame ROS 2 bag with given weights, end to end: issue 52's "under 5 minutes on the 2-core
CPU with the shipped weights".

    .venv/bin/python benchmarks/run_bag.py --out runs/run_bag [--weights small] [--frames 300] [--every N]

The bag is a simulated session (vlp32, MEDIUM crowd, seed 7: in neither the training nor the test split of
scripts/make_data.sh) written as a ROS 2 MCAP bag the way a robot records one: PointCloud2 on /points in the lidar
frame `velodyne`, the lidar's mount on `base_link` on /tf_static and the odometry odom -> base_link on /tf. The
session is the simulation's first run (s01_run: a crowd walks through it; the mapping session before it is nearly
empty and is not in the bag). The bag is cached in --out, so a rerun only times `sogm run`.

`sogm run BAG --topic /points --out OUT/run --weights W` runs as a subprocess into a fresh OUT/run; its wall
time and the CPU time of its whole process tree (resource.getrusage(RUSAGE_CHILDREN): the annotation workers
included) are measured, the per-stage seconds are read from OUT/run/.stages/, and the table, the total against
the 5-minute target and the load average before and after are printed and written to OUT/run_bag.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

TARGET_S = 300.0
STAGES = ("import", "annotate", "labels", "train", "calibrate", "costmaps", "map", "view", "summary")


def mount() -> np.ndarray:
    """T_base_lidar: the lidar 0.25 m forward, 0.1 m right, 0.45 m up, turned 0.5 rad to the left."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.5).as_matrix()
    T[:3, 3] = [0.25, -0.1, 0.45]
    return T


def build_bag(out: Path, frames: int, seed: int) -> Path:
    """OUT/bag_s{seed}_f{frames}: the simulated run session as a ROS 2 MCAP bag (cached)."""
    from sogm.importers.bags import write_bag
    from sogm.importers.pointcloud2 import encode_pointcloud2
    from sogm.simulator import simulate

    bag = out / f"bag_s{seed}_f{frames}"
    if (bag / "metadata.yaml").is_file():
        print(f"[bench] bag {bag}: cached")
        return bag
    t0 = time.perf_counter()
    log = simulate(out / f"sim_s{seed}_f{frames}", sessions=2, frames=frames, seed=seed, preset="vlp32",
                   crowd="MEDIUM", progress=False)
    session = log.session("s01_run")
    M = mount()
    M_inv = np.linalg.inv(M)
    clouds, tf = [], []
    for i, T_odom_lidar in enumerate(session.gt_poses()):
        f = session.read_frame(i)
        clouds.append((f.stamp, encode_pointcloud2({"x": f.points[:, 0], "y": f.points[:, 1], "z": f.points[:, 2],
                                                     "intensity": f.intensity, "ring": f.ring, "time": f.time})))
        tf.append((f.stamp, "odom", "base_link", T_odom_lidar @ M_inv))
    part = bag.with_name(bag.name + ".part")
    shutil.rmtree(part, ignore_errors=True)
    write_bag(part, "mcap", clouds, topic="/points", frame_id="velodyne", tf_static=[("base_link", "velodyne", M)],
              tf=tf)
    part.rename(bag)
    print(f"[bench] bag {bag}: {len(clouds)} sweeps, built in {time.perf_counter() - t0:.0f} s")
    return bag


def stage_seconds(run_dir: Path) -> dict[str, float]:
    """OUT/run/.stages/NAME holds "12.3 s" per finished stage."""
    return {n: float((run_dir / ".stages" / n).read_text().split()[0]) for n in STAGES
            if (run_dir / ".stages" / n).is_file()}


def cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/run_bag"))
    ap.add_argument("--weights", default="small", help="shipped name or file for sogm run --weights (default small)")
    ap.add_argument("--frames", type=int, default=300, help="sweeps in the bag (default 300)")
    ap.add_argument("--every", type=int, help="sogm run --every: costmaps at every N-th frame (default: its own, 1)")
    ap.add_argument("--seed", type=int, default=7, help="simulation seed (default 7: in no split)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    bag = build_bag(args.out, args.frames, args.seed)

    run_dir = args.out / "run"
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run: sogm run would resume and skip finished stages
    sogm = Path(sys.executable).with_name("sogm")
    cmd = [str(sogm), "run", str(bag), "--topic", "/points", "--out", str(run_dir), "--weights", str(args.weights),
           *(["--every", str(args.every)] if args.every else [])]
    print("[bench] " + " ".join(cmd), flush=True)
    load_before = os.getloadavg()
    cpu0, t0 = cpu_children(), time.perf_counter()
    with open(args.out / "run.log", "w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    wall, cpu = time.perf_counter() - t0, cpu_children() - cpu0
    load_after = os.getloadavg()
    if rc != 0:
        print((args.out / "run.log").read_text()[-4000:])
        print(f"[bench] sogm run failed with exit code {rc}")
        return rc

    stages = stage_seconds(run_dir)
    print("\n| stage | seconds |\n|---|---|")
    for n, s in stages.items():
        print(f"| {n} | {s:.1f} |")
    print(f"| sum of stages | {sum(stages.values()):.1f} |")
    print(f"| **whole process, wall** | **{wall:.1f}** |")
    print(f"| whole process tree, CPU | {cpu:.1f} |")
    met = wall < TARGET_S
    print(f"\ntotal {wall:.1f} s wall ({wall / 60:.2f} min), {cpu:.1f} s CPU, against the {TARGET_S / 60:.0f}-minute "
          f"target: {'met' if met else 'NOT met'}")
    print("load average (1, 5, 15 min): before " + ", ".join(f"{x:.2f}" for x in load_before)
          + "; after " + ", ".join(f"{x:.2f}" for x in load_after))
    latency = json.loads((run_dir / "costmaps" / "latency.json").read_text())
    result = {"command": cmd, "frames": args.frames, "seed": args.seed, "weights": str(args.weights),
              "stages_s": stages, "wall_s": wall, "cpu_s": cpu, "target_s": TARGET_S, "met": met,
              "load_before": load_before, "load_after": load_after, "cpu_count": os.cpu_count(),
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "latency": latency,
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    (args.out / "run_bag.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
