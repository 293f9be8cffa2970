"""How far the GtSOGM oracle's coarse rollout strays from the exact one, and what it saves.

    .venv/bin/python benchmarks/oracle_stride.py [--episodes 24] [--strides 2 4]

The oracle (sogm.navigation.simenv.NavSim.true_future) rolls the crowd 4 s forward at every replan; stride s runs ORCA
at s sim steps a step and interpolates. Stride 1 is exact: the episode, stepped on, repeats it. For worlds of
every crowd level, a robot driving a straight line, and rollouts every 2 s, this prints the position error of
each stride against stride 1 at 1, 2, 3 and 4 s ahead (median and 95th percentile over the people who walk at
least 0.3 m by then, inattentive and attentive apart) and the time of one rollout.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=24, help="worlds (seeds from 100, crowd levels cycling)")
    ap.add_argument("--strides", type=int, nargs="+", default=[2, 4])
    ap.add_argument("--inattentive", type=float, default=0.25)
    args = ap.parse_args()
    from sogm.navigation.config import CROWD_LEVELS
    from sogm.navigation.simenv import NavSim

    n_steps, horizons = 41, (10, 20, 30, 40)
    errors = {s: {True: [], False: []} for s in args.strides}
    seconds = {s: [] for s in [1, *args.strides]}
    for e in range(args.episodes):
        env = NavSim(100 + e, CROWD_LEVELS[e % 3], inattentive=args.inattentive)
        heading = env.goal - env.xy
        v = 0.5 * heading / max(np.hypot(*heading), 1e-9)  # 0.5 m/s towards the goal
        for _ in range(4):
            for _ in range(20):
                env.step(v if env.static_clearance() > 0.1 else np.zeros(2), render=False)
            path = env.xy + np.outer(np.arange(n_steps) * env.dt, v)
            t0 = time.perf_counter()
            exact, _ = env.true_future(n_steps, path, stride=1)
            seconds[1].append(time.perf_counter() - t0)
            for s in args.strides:
                t0 = time.perf_counter()
                coarse, _ = env.true_future(n_steps, path, stride=s)
                seconds[s].append(time.perf_counter() - t0)
                err = np.hypot(*(coarse - exact).transpose(2, 0, 1))[list(horizons)]  # (H, A)
                walked = np.hypot(*(exact[list(horizons)] - exact[0]).transpose(2, 0, 1))
                err[walked < 0.3] = np.nan  # people standing (waiting, chatting) are easy for any stride
                for inatt in (True, False):
                    sel = env.sim.crowd.inattentive == inatt
                    if sel.any():
                        errors[s][inatt].append(err[:, sel])
    print(f"{args.episodes} worlds x 4 rollouts; position error against stride 1 (m), median / 95th percentile")
    print("| stride | people | " + " | ".join(f"{h / 10:.0f} s" for h in horizons) + " | ms per rollout |")
    print("|---|---|" + "---|" * (len(horizons) + 1))
    print(f"| 1 | all | exact | | | | {1e3 * np.mean(seconds[1]):.0f} |")
    for s in args.strides:
        for inatt in (True, False):
            if not errors[s][inatt]:
                continue
            err = np.concatenate(errors[s][inatt], axis=1)
            cells = " | ".join(f"{np.nanmedian(row):.2f} / {np.nanpercentile(row, 95):.2f}" for row in err)
            who = "inattentive" if inatt else "attentive"
            n = int(np.isfinite(err[-1]).sum())
            print(f"| {s} | {who} ({n} at 4 s) | {cells} | {1e3 * np.mean(seconds[s]):.0f} |")


if __name__ == "__main__":
    main()
