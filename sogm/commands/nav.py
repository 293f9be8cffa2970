"""`sogm nav --episodes N --predictor P ... --out DIR`: closed-loop navigation among simulated crowds.

Runs every predictor on the same episodes (sogm.navigation.runner.run_many: resumable, one json per episode under
DIR/<predictor>/) and writes DIR/table.md, summary.json and metrics.png.

What the robot knows: by default its map is the annotation of a mapping session of the building (built once per
world and cached under --map-cache, DIR/maps by default) and its pose comes from its lidar; `--map-source true
--pose-source true` (or `--set map_source=true --set pose_source=true`) gives it the simulator's map and pose.

A trained policy: `--policy POLICY.zip` (sogm rl train) drives the same episodes in the full simulator, with the
simulator's pose (sogm.rl.full_sim); without --predictor, only the policies run. `--policy-forecast tracker network`
gives a policy trained with a forecast observation the tracker's or --run's network forecast of the sweeps in place
of its own (rows ppo-NAME+tracker, ppo-NAME+network); "own" is the one it was trained with.

A learned cost: `--cost learned.json` (sogm learch train) plans through it instead of the hand-set cost.

Settings: the flags below set the common NavConfig fields; `--config FILE` (JSON, e.g. configs/nav.json) and
`--set section.field=value` (repeatable) reach every field, the nested planner, risk and perception sections
included, and apply after the flags, --set last:
    sogm nav --out DIR --set planner.w_time=2 --set perception.coast=false --set replan_period=0.4
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.core.settings import settings_from_args
from sogm.learch.nav import with_learned_cost
from sogm.navigation.config import CROWD_LEVELS, MAP_SOURCES, POSE_SOURCES, NavConfig
from sogm.navigation.predictors import NETWORK_PREDICTORS, PREDICTORS
from sogm.navigation.runner import episode_plan, plot, run_many
from sogm.navigation.stats import summarise, table
from sogm.rl.full_sim import run_policy_many
from sogm.rl.sweep_forecast import SOURCES as SWEEP_SOURCES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=6, help="episodes per predictor (crowd levels cycle)")
    p.add_argument("--predictor", nargs="+", choices=PREDICTORS, help="default: nopreds, or none with --policy")
    p.add_argument("--run", help="trained run directory (for deepsogm and deeplinsogm)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--crowd", nargs="+", default=list(CROWD_LEVELS), help="crowd levels to cycle through")
    p.add_argument("--time-limit", type=float, default=NavConfig.time_limit)
    p.add_argument("--replan-period", type=float, default=NavConfig.replan_period)
    p.add_argument("--latency", type=float, default=NavConfig.latency,
                   help="s from a sweep to driving the plan made from it: the robot's compute time "
                        "(NavConfig.latency)")
    p.add_argument("--network-latency", type=float, default=NavConfig.network_latency,
                   help="deepsogm, deeplinsogm: run the network beside the planner, its forecast reaching the planner "
                        "this many s after its sweep (then --latency is the planner's own); default: in the replan")
    p.add_argument("--inattentive", type=float, default=NavConfig.inattentive,
                   help="fraction of people who do not avoid the robot")
    p.add_argument("--network-present-only", action="store_true",
                   help="deepsogm, deeplinsogm: t = 0 from the network alone, without the perceived points "
                        "(NavConfig.observed_present)")
    p.add_argument("--track-at-replans", action="store_true",
                   help="the tracker reads only the sweeps the replans read (NavConfig.track_every_sweep off)")
    p.add_argument("--map-source", choices=MAP_SOURCES, default=NavConfig.map_source,
                   help="the robot's map: the annotation of a mapping session of the building, or the simulator's "
                        "static map of the episode (NavConfig.map_source)")
    p.add_argument("--pose-source", choices=POSE_SOURCES, default=NavConfig.pose_source,
                   help="the robot's pose: lidar localisation against its map, or the simulator's "
                        "(NavConfig.pose_source)")
    p.add_argument("--map-cache", type=Path, metavar="DIR",
                   help="folder of the worlds' prior maps, shared by every run of the same worlds (default: OUT/maps)")
    p.add_argument("--cost", type=Path, metavar="FILE",
                   help="plan through a learned cost (a learned.json of `sogm learch train`) instead of the hand-set "
                        "one; it brings its planner and risk settings (NavConfig.cost, docs/learch.md)")
    p.add_argument("--policy", type=Path, nargs="+", metavar="POLICY.zip",
                   help="also drive the episodes with trained policies (sogm rl train) in the full simulator")
    p.add_argument("--policy-forecast", nargs="+", choices=("own",) + SWEEP_SOURCES, default=["own"],
                   help="the forecast a --policy reads: its own source, or the tracker's or --run's network forecast "
                        "of the sweeps (one row per source)")
    p.add_argument("--trace", action="store_true", help="also save each episode's trace (for sogm nav-view)")
    p.add_argument("--workers", type=int, default=1, help="episodes run at once, in separate processes")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="a settings file (JSON) of NavConfig fields, with planner, risk and perception sections, "
                        "e.g. configs/nav.json; applied after the flags above")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                   help="one NavConfig field, e.g. planner.w_time=2 or replan_period=0.4 (repeatable; applied "
                        "after --config)")


def nav_config(args: argparse.Namespace) -> NavConfig:
    """The NavConfig of the flags, then --config, then --set."""
    cfg = NavConfig(time_limit=args.time_limit, replan_period=args.replan_period, latency=args.latency,
                    network_latency=args.network_latency, inattentive=args.inattentive,
                    observed_present=not args.network_present_only, track_every_sweep=not args.track_at_replans,
                    map_source=args.map_source, pose_source=args.pose_source)
    return settings_from_args(cfg, args.config, args.set)


def run(args: argparse.Namespace) -> int:
    if args.predictor is None:
        args.predictor = [] if args.policy else ["nopreds"]
    if args.episodes < 1:
        raise SogmError(f"--episodes must be >= 1, got {args.episodes}")
    if needs_run := [p for p in args.predictor if p in NETWORK_PREDICTORS and not args.run]:
        raise SogmError(f"--predictor {needs_run[0]} needs --run RUN (a trained run directory)")
    if args.policy and "network" in args.policy_forecast and not args.run:
        raise SogmError("--policy-forecast network needs --run RUN (a trained run directory)")
    cfg, planner = with_learned_cost(nav_config(args), args.cost)  # planner None: the hand-set cost
    plan = episode_plan(args.episodes, args.seed, tuple(c.upper() for c in args.crowd))
    results = {p: run_many(p, plan, cfg, args.out, args.run, args.trace, args.workers, args.map_cache, planner)
               for p in args.predictor}
    for policy in args.policy or ():
        for source in args.policy_forecast:
            name, rows = run_policy_many(policy, plan, cfg, args.out, traces=args.trace,
                                         forecast_from=None if source == "own" else source, run=args.run,
                                         workers=args.workers)
            results[name] = rows
    summaries = {p: summarise(r) for p, r in results.items()}
    text = table(summaries)
    write_text(args.out / "table.md", text + "\n")
    write_json(args.out / "summary.json", summaries)
    plot(results, args.out / "metrics.png")
    print(text)
    print(f"wrote {args.out / 'table.md'}, summary.json, metrics.png and per-episode json under {args.out}")
    return 0
