"""How many seconds of foresight of people's paths the planner needs: the robot-blind oracle cut short.

    .venv/bin/python benchmarks/oracle_foresight.py --out DIR [--foresight 1.0 2.0] [--episodes 204] [--workers 2]

GtBlindSOGM (sogm.navigation.episode.Navigator.future_without_robot) knows the crowd's true future without the
robot. Here it knows it only for the first F s of each forecast; after that every person goes on at the velocity
they have at F s (F = 0.1 is close to GtLinSOGM: perfect perception, constant velocity). Each F is run on the same
episodes as `sogm nav` (seeds from 100, replanning every 0.2 s, latency 0.1 s) into DIR/foresight_F/gtblindsogm,
and the table printed; `benchmarks/nav_compare.py` pairs the folders with GtBlindSOGM's and GtLinSOGM's.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator
from sogm.navigation.runner import episode_plan, run_many
from sogm.navigation.stats import summarise, table

FORESIGHT_VARIABLE = "SOGM_BENCH_FORESIGHT"  # how the worker processes (spawned: they re-import this file) learn F


def _future_cut_short(self, n_steps: int, dt: float):
    xy, radius = self.env.true_future(n_steps, None, self.cfg.oracle_stride)
    k = max(1, int(round(float(os.environ[FORESIGHT_VARIABLE]) / dt)))
    if k < n_steps - 1:
        vel = (xy[k] - xy[k - 1]) / dt
        xy[k + 1:] = xy[k] + (np.arange(1, n_steps - k) * dt)[:, None, None] * vel
    return xy, radius


if FORESIGHT_VARIABLE in os.environ:
    Navigator.future_without_robot = _future_cut_short


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--foresight", type=float, nargs="+", default=[1.0, 2.0], help="s of true future")
    ap.add_argument("--episodes", type=int, default=204)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cfg = NavConfig(replan_period=0.2, latency=0.1)
    Navigator.future_without_robot = _future_cut_short  # for episodes run in this process (one worker)
    rows = {}
    for f in args.foresight:
        os.environ[FORESIGHT_VARIABLE] = str(f)
        out = args.out / f"foresight_{f:g}"
        rows[f"foresight {f:g} s"] = summarise(run_many("gtblindsogm", episode_plan(args.episodes, args.seed), cfg,
                                                        out, workers=args.workers))
    print(table(rows))


if __name__ == "__main__":
    main()
