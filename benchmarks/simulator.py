"""Simulator speed: frames/s and rays/s per preset, with a breakdown (static cast, people, crowd, writing).

    .venv/bin/python benchmarks/simulator.py [--frames 60] [--preset vlp32] [--crowd MEDIUM]
        [--crowd-behaviour random intent]

Peers measured in the same run: the bare open3d cast of the same rays against the static scene
(the floor for any ray-casting simulator), and the full `simulate()` including file writing; each crowd behaviour
(random-goal and intent crowds, sogm.simulator.intent) side by side.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import open3d as o3d

from sogm.simulator import Simulation, simulate
from sogm.simulator.crowd import BEHAVIOURS


def bench(preset: str, crowd: str, frames: int, seed: int, behaviour: str = "random") -> dict:
    sim = Simulation(seed, preset, crowd, session_index=1, autopilot=True, duration=frames * 0.1 + 5,
                     crowd_behaviour=behaviour)
    sim.step()  # warm-up
    t, c = time.perf_counter(), time.process_time()
    n_pts = 0
    for _ in range(frames):
        f = sim.step()
        n_pts += len(f)
    dt_step = (time.perf_counter() - t) / frames
    cpu_step = (time.process_time() - c) / frames  # all threads: on a loaded machine steadier than wall time
    rays = sim.preset.columns * sim.preset.rings
    # peer: the bare static cast of one sweep's rays
    d = sim.lidar.dirs.reshape(-1, 3).astype(np.float32)
    r = o3d.core.Tensor(np.concatenate([np.broadcast_to(sim.robot_pose[:3, 3].astype(np.float32), d.shape), d], 1))
    sim.lidar.scene.cast_rays(r)
    t = time.perf_counter()
    for _ in range(10):
        sim.lidar.scene.cast_rays(r)
    dt_cast = (time.perf_counter() - t) / 10
    # crowd only
    t = time.perf_counter()
    for _ in range(frames):
        sim.step(render=False)
    dt_crowd = (time.perf_counter() - t) / frames
    return {"preset": preset, "crowd": crowd, "people": sim.n_people, "rays": rays, "pts": n_pts / frames,
            "step_s": dt_step, "cpu_s": cpu_step, "cast_s": dt_cast, "crowd_s": dt_crowd}


def quality(s) -> None:
    """Figures that say whether a run session looks like a real one."""
    from sogm.simulator import ROBOT_RADIUS, World

    n = len(s)
    labels = [s.gt_labels(i) for i in range(n)]
    counts = np.bincount(np.concatenate(labels), minlength=5)
    rays = s.meta["sensor"]["rings"] * s.meta["sensor"]["columns"]
    a = np.load(s.root / "gt" / "agents.npz")
    P = s.gt_poses()
    speed = np.linalg.norm(a["vel"], axis=-1)
    gap = np.linalg.norm(a["xy"][:n] - P[:, None, :2, 3], axis=-1) - a["radius"] - ROBOT_RADIUS
    v_robot = np.linalg.norm(np.diff(P[:, :2, 3], axis=0), axis=1) / 0.1
    world = World.load(s.root / "gt" / "world.json")
    share = " ".join(f"{k} {100 * counts[i] / counts.sum():.1f}%" for i, k in
                     enumerate(["uncertain", "ground", "permanent", "movable", "dynamic"]) if i)
    print(f"run session ({s.meta['layout']}, {s.meta['people']} people, {n} frames): returns "
          f"{np.mean([len(x) for x in labels]) / rays * 100:.1f}% of rays; {share}; frames with people "
          f"{np.mean([np.any(x == 4) for x in labels]) * 100:.0f}%")
    print(f"  people walking speed median {np.median(speed[speed > 0.3]):.2f} m/s (max {speed.max():.2f}), "
          f"standing {np.mean(speed < 0.1) * 100:.0f}% of samples, min gap to robot {gap.min():.2f} m; robot "
          f"{v_robot.min():.2f}-{v_robot.max():.2f} m/s, "
          f"min clearance {world.clearance(P[:, :2, 3]).min() - ROBOT_RADIUS:.2f} m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", nargs="*", default=["vlp32", "os0-64"])
    ap.add_argument("--crowd", default="MEDIUM")
    ap.add_argument("--crowd-behaviour", nargs="+", choices=BEHAVIOURS, default=list(BEHAVIOURS))
    args = ap.parse_args()
    print(f"load: {os.getloadavg()[0]:.2f} (1 min), cpus: {os.cpu_count()}, open3d {o3d.__version__}")
    for preset, behaviour in [(p, b) for p in args.preset for b in args.crowd_behaviour]:
        b = bench(preset, args.crowd, args.frames, args.seed, behaviour)
        print(f"[{preset} {b['crowd']} {behaviour}, {b['people']} people] step (sweep+crowd, no I/O): "
              f"{1 / b['step_s']:.1f} frames/s, "
              f"{b['rays'] / b['step_s'] / 1e6:.2f} M rays/s, CPU {b['cpu_s'] * 1e3:.1f} ms/frame (all threads), "
              f"{b['pts']:.0f} points/frame | "
              f"bare static cast: {1 / b['cast_s']:.1f} frames/s "
              f"(sim step = {b['step_s'] / b['cast_s']:.1f}x bare cast) | "
              f"crowd step alone: {b['crowd_s'] * 1e3:.2f} ms")
    with tempfile.TemporaryDirectory() as d:
        for behaviour in args.crowd_behaviour:
            t, c = time.perf_counter(), time.process_time()
            simulate(f"{d}/{behaviour}", sessions=1, frames=args.frames, seed=args.seed, preset="vlp32",
                     crowd=args.crowd, progress=False, crowd_behaviour=behaviour)
            total, cpu = time.perf_counter() - t, time.process_time() - c
            print(f"simulate(sessions=1, frames={args.frames}, vlp32, {behaviour}) end to end incl. world, planning, "
                  f"writing: {total:.2f} s = {args.frames / total:.1f} frames/s (CPU {cpu / args.frames * 1e3:.1f} "
                  "ms/frame)")
        for behaviour in args.crowd_behaviour:
            log = simulate(f"{d}/q_{behaviour}", sessions=2, frames=args.frames, seed=args.seed, crowd=args.crowd,
                           progress=False, crowd_behaviour=behaviour)
            print(f"{behaviour} crowd:", end=" ")
            quality(log.session("s01_run"))
        t = time.perf_counter()
        simulate(d + "/b", sessions=2, frames=20, seed=0, preset="vlp32", crowd="MEDIUM", progress=False)
        tiny = time.perf_counter() - t
    print(f"tiny_log fixture simulate(sessions=2, frames=20): {tiny:.2f} s")


if __name__ == "__main__":
    main()
