"""Replanning rate on the full 95 x 95 x 41 grid: risk maps + time-expanded sweep, against its peers.

    .venv/bin/python benchmarks/planner.py [--repeats 20] [--threads 2]

Scene: a corridor with pillars and 12 people walking at 0.8-1.5 m/s (a synthetic, deterministic SOGM).
Peers measured in the same run: a plain heap Dijkstra on the same time-expanded graph (same optimum),
and the static 2D A* (which ignores time). Target: full replanning >= 5 Hz on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def synthetic_sogm(seed: int = 0, people: int = 12) -> np.ndarray:
    from sogm.core.grid import GridConfig

    g = GridConfig()
    h, dl = g.size, g.dl
    s = np.zeros((g.n_steps, 3, h, h), np.float32)
    s[:, 0, :6, :] = s[:, 0, -6:, :] = 1.0  # corridor walls
    for c in (20, 50, 75):
        s[:, 0, 30:34, c:c + 4] = 1.0  # pillars
    s[:, 1, 60:64, 40:46] = 1.0  # a parked cart
    rng = np.random.default_rng(seed)
    rr, cc = np.mgrid[0:h, 0:h]
    for _ in range(people):
        p = rng.uniform(-5, 5, 2)
        v = rng.normal(size=2)
        v *= rng.uniform(0.8, 1.5) / np.linalg.norm(v)
        for t in range(g.n_steps):
            x, y = p + v * t * g.dt
            d = np.hypot(cc * dl - (x + h // 2 * dl), rr * dl - (y + h // 2 * dl))
            s[t, 2] = np.maximum(s[t, 2], np.clip(1.2 - d / 0.25, 0, 1) * 0.9)
    return s


CPU: dict[str, float] = {}  # CPU seconds per call (all threads): steadier than wall time on a shared machine


def timed(fn, repeats: int, name: str = "") -> tuple[float, object]:
    fn()  # warm up
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        out = fn()
    CPU[name] = (time.process_time() - c0) / repeats
    return (time.perf_counter() - t0) / repeats, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    torch.set_num_threads(args.threads)
    from scipy.ndimage import binary_dilation

    from sogm.costmap import compute_risk
    from sogm.costmap.nav2 import disc_footprint
    from sogm.planning import PlannerConfig, SpatiotemporalPlanner, astar_2d, cost_to_go
    from sogm.planning.spatiotemporal import heap_dijkstra

    sogm = synthetic_sogm()
    h = sogm.shape[-1]
    goal = (h // 2 + 10, h - 1)
    cfg = PlannerConfig()
    planner = SpatiotemporalPlanner(cfg)
    t_risk, maps = timed(lambda: compute_risk(sogm), args.repeats, "risk")
    blocked = binary_dilation(maps.static_occ >= 0.5, structure=disc_footprint(0.3, 0.12))
    t_ctg, terminal = timed(lambda: cost_to_go(maps.static, goal, blocked, weight=cfg.w_static), args.repeats, "ctg")
    t_plan, path = timed(lambda: planner.plan(maps.dynamic, terminal, maps.static, blocked=blocked), args.repeats,
                         "plan")
    t_astar, p2 = timed(lambda: astar_2d(maps.static, (h // 2, h // 2), goal, blocked), args.repeats, "astar")
    t0, c0 = time.perf_counter(), time.process_time()
    ref = heap_dijkstra(planner, maps.dynamic, terminal, maps.static, blocked=blocked)
    t_heap = time.perf_counter() - t0
    CPU["heap"] = time.process_time() - c0
    full = t_risk + t_ctg + t_plan

    print(f"grid {h}x{h}x{sogm.shape[0]} (dl 0.12 m, dt 0.1 s); lattice {cfg.n_steps} steps "
          f"of {cfg.dt} s x {len(planner.moves)} moves (v_max {cfg.v_max} m/s); threads {args.threads}; "
          f"load {os.getloadavg()[0]:.2f}")
    cpu_full = CPU["risk"] + CPU["ctg"] + CPU["plan"]
    rows = [("risk maps", t_risk, CPU["risk"], ""), ("cost-to-go (scipy)", t_ctg, CPU["ctg"], ""),
            ("sweep planner", t_plan, CPU["plan"], f"cost {path.cost:.4f}"),
            ("heap Dijkstra (peer)", t_heap, CPU["heap"],
             f"cost {ref:.4f}; sweep {t_heap / t_plan:.0f}x faster, "
             f"same optimum: {abs(ref - path.cost) < 1e-3 * max(1, ref)}"),
            ("static 2D A* (peer)", t_astar, CPU["astar"], f"{p2.expanded} expansions"),
            ("full replan (risk + cost-to-go + sweep)", full, cpu_full, "")]
    print(f"{'stage':<42}{'wall ms':>9}{'Hz':>8}{'CPU ms':>9}{'CPU Hz':>8}")
    for name, wall, cpu, note in rows:
        print(f"{name:<42}{wall * 1e3:9.1f}{1 / wall:8.1f}{cpu * 1e3:9.1f}{1 / cpu:8.1f}  {note}")
    print(f"target >= 5 Hz full replanning: wall {'met' if 1 / full >= 5 else 'NOT met'} at load "
          f"{os.getloadavg()[0]:.1f}; CPU-time rate {1 / cpu_full:.1f} Hz "
          f"({'met' if 1 / cpu_full >= 5 else 'NOT met'})")

if __name__ == "__main__":
    main()
