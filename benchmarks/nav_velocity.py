"""How fast the navigator's forecasts move what the lidar sees: the tracker's velocities (LinSOGM) and the
network's t = 0 motion field (DeepFlowSOGM), against the true velocity of the person each point lies on.

    .venv/bin/python benchmarks/nav_velocity.py --run RUN [--episodes 6] [--seed 100]     # ~2 min

Each episode is driven by DeepLinSOGM (the network in the replan, so every replan has a fresh motion field and
fresh tracks from the same sweep). At every replan, each perceived point (off the map) within a person's radius
+ 0.15 m of their centre is read: its track's velocity, and the network's flow in its cell. Points are pooled
over replans and episodes, walkers (true speed > 0.3 m/s) apart from people standing.
"""

from __future__ import annotations

import argparse

import numpy as np

from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator, run_episode
from sogm.navigation.runner import episode_plan
from sogm.tracking.perception import robot_xy_to_cells, world_to_robot, yaw_rotation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="a run trained with net2d.advect")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()
    found = {"network": [], "tracker": [], "true": []}
    replan = Navigator.replan

    def read_velocities(nav: Navigator, step: int) -> None:
        replan(nav, step)
        flow, points = nav.builder.predictor.last_flow, nav.perceiver.last_new
        if flow is None or not len(points):
            return
        people, pose, grid = nav.env.sim.agents(), nav.env.pose, nav.builder.predictor.config.grid
        d = np.hypot(*(points[:, None] - people["xy"][None]).transpose(2, 0, 1))
        on = np.argmin(d, 1)
        f = flow[0].float().cpu().numpy() * (grid.dl / grid.dt)  # m/s, robot frame, x then y
        rows, cols, inside = robot_xy_to_cells(world_to_robot(points, pose), grid)
        keep = (d[np.arange(len(points)), on] < people["radius"][on] + 0.15) & inside
        found["network"].append(f[:, rows[keep], cols[keep]].T @ yaw_rotation(pose[2]).T)
        found["tracker"].append(nav.perceiver.point_velocities()[keep])
        found["true"].append(people["vel"][on[keep]])

    Navigator.replan = read_velocities
    cfg = NavConfig(replan_period=0.2, latency=0.1)
    for seed, crowd in episode_plan(args.episodes, args.seed):
        run_episode(seed, crowd, "deeplinsogm", cfg, args.run)
        print(f"episode {seed} {crowd}: {sum(len(v) for v in found['true'])} points so far", flush=True)
    v = {k: np.concatenate(x) for k, x in found.items()}
    speed = np.hypot(*v["true"].T)
    print("| points on | points | network error m/s, mean (median) | tracker error m/s, mean (median) | "
          "network / tracker / true speed m/s |")
    print("|---|---|---|---|---|")
    for name, m in (("walkers", speed > 0.3), ("people standing", speed <= 0.3)):
        err = {k: np.hypot(*(v[k][m] - v["true"][m]).T) for k in ("network", "tracker")}
        sp = [np.hypot(*v[k][m].T).mean() for k in ("network", "tracker", "true")]
        print(f"| {name} | {m.sum()} | {err['network'].mean():.3f} ({np.median(err['network']):.3f}) | "
              f"{err['tracker'].mean():.3f} ({np.median(err['tracker']):.3f}) | "
              f"{sp[0]:.2f} / {sp[1]:.2f} / {sp[2]:.2f} |")


if __name__ == "__main__":
    main()
