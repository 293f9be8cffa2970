"""`sogm learch demos|train|eval`: learned costs from demonstrations (dynamic LEARCH; docs/learch.md).

    sogm learch demos expert --out DIR [--episodes N --seed S --crowd ... --predictor P --hidden FILE ...]
    sogm learch demos pedestrians LOG --session ID --out DIR [--duration 8 --min-path 3 --period 0.3]
    sogm learch demos robot LOG --session ID --out DIR [--source annotation --duration S --period 0.3]
    sogm learch train DEMO... --out learned.json [--val DEMO...] [--iterations N --corridor W --filter K ...]
    sogm learch eval learned.json DEMO... [--json OUT] [--hidden FILE]

DEMO: demonstration npz files or folders of them. Settings: the flags set the common LearchConfig fields;
--config FILE and --set field=value (e.g. --set planner.v_max=1.8) reach every field, after the flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.commands import add_settings_arguments
from sogm.core.errors import SogmError
from sogm.core.io import write_json
from sogm.core.settings import apply_settings, settings_from_args
from sogm.learch.config import HYPOTHESES, LearchConfig
from sogm.learch.cost import LearnedCost
from sogm.learch.demos import demo_files, load_demo, load_demos, read_meta
from sogm.learch.experts import DEFAULT_HIDDEN, ExpertConfig, expert_demo
from sogm.learch.sources import pedestrian_demos, robot_demos
from sogm.learch.train import cost_correlation, evaluate, prepare, train, weight_correlation
from sogm.navigation.config import CROWD_LEVELS
from sogm.navigation.predictors import PREDICTORS


def _demos_arguments(p: argparse.ArgumentParser) -> None:
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    e = kinds.add_parser("expert", help="synthetic experts in the simulator, driven by a hidden cost")
    e.add_argument("--out", type=Path, required=True, help="folder of demonstrations (one npz per episode)")
    e.add_argument("--episodes", type=int, default=8)
    e.add_argument("--seed", type=int, default=0, help="first episode seed")
    e.add_argument("--crowd", nargs="+", default=["MEDIUM", "HIGH"], choices=CROWD_LEVELS)
    e.add_argument("--predictor", default=ExpertConfig.predictor, choices=PREDICTORS, help="whose SOGM it sees")
    e.add_argument("--run", help="trained run (network predictors)")
    e.add_argument("--hidden", type=Path, help=f"the hidden cost, a learned.json (default: {DEFAULT_HIDDEN})")
    for name in ("goal_distance", "replan_period", "noise", "cost_noise", "detour_rate", "detour_duration",
                 "sight"):
        e.add_argument(f"--{name.replace('_', '-')}", type=float, default=getattr(ExpertConfig, name),
                       help=f"ExpertConfig.{name}")
    for kind, what in (("pedestrians", "the people of a simulated session (gt/agents.npz)"),
                       ("robot", "a log session's robot trajectory (annotation poses), the goal at its end")):
        k = kinds.add_parser(kind, help=what)
        k.add_argument("log", help="a log folder")
        k.add_argument("--session", required=True, help="session id")
        k.add_argument("--out", type=Path, required=True)
        k.add_argument("--period", type=float, default=0.3, help="s between timesteps")
        k.add_argument("--duration", type=float, default=8.0 if kind == "pedestrians" else None,
                       help="s per demonstration" + (" (default: the whole session)" if kind == "robot" else ""))
        if kind == "pedestrians":
            k.add_argument("--min-path", type=float, default=3.0, help="m a person walks in a demonstration")
            k.add_argument("--max-demos", type=int)
        else:
            k.add_argument("--source", choices=("annotation", "gt"), default="annotation",
                           help="the SOGM labels the features read")


def add_arguments(p: argparse.ArgumentParser) -> None:
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    _demos_arguments(actions.add_parser("demos", help="write demonstrations (expert, pedestrians, robot)"))
    t = actions.add_parser("train", help="learn a cost from demonstrations into a JSON file")
    t.add_argument("demos", nargs="+", help="demonstration files or folders")
    t.add_argument("--out", type=Path, required=True, help="the learned cost (JSON)")
    t.add_argument("--val", nargs="+", help="held-out demonstrations: validation loss per iteration")
    t.add_argument("--iterations", type=int, default=LearchConfig.iterations)
    t.add_argument("--hypothesis", choices=HYPOTHESES, default=LearchConfig.hypothesis)
    t.add_argument("--unbalanced", action="store_true", help="no balanced projection")
    t.add_argument("--corridor", type=float, help="replan the example within this many m of the demonstration")
    t.add_argument("--filter", type=float, metavar="K", help="drop timesteps with slack above median + K MAD")
    t.add_argument("--tree-features", type=int, default=0, help="regression trees added as features")
    t.add_argument("--features", nargs="+", help="feature names (default: all registered defaults)")
    add_settings_arguments(t, "LEARCH (sogm.learch.config.LearchConfig)")
    v = actions.add_parser("eval", help="a cost's margin loss on held-out demonstrations")
    v.add_argument("cost", type=Path, help="a learned cost (JSON)")
    v.add_argument("demos", nargs="+")
    v.add_argument("--json", type=Path, help="write the scores here")
    v.add_argument("--hidden", type=Path, help="a known cost to correlate with (default: the demonstrations')")


def _run_expert(args) -> int:
    hidden = LearnedCost.load(args.hidden) if args.hidden else LearnedCost.linear(DEFAULT_HIDDEN)
    cfg = ExpertConfig(predictor=args.predictor, goal_distance=args.goal_distance, replan_period=args.replan_period,
                       noise=args.noise, cost_noise=args.cost_noise, detour_rate=args.detour_rate,
                       detour_duration=args.detour_duration, sight=args.sight)
    args.out.mkdir(parents=True, exist_ok=True)
    hidden.save(args.out / "hidden.json")
    for i in tqdm(range(args.episodes), desc="experts", unit="episode"):
        seed, crowd = args.seed + i, args.crowd[i % len(args.crowd)]
        path = args.out / f"expert_{seed:04d}_{crowd}.npz"
        if not path.exists():  # a rerun resumes
            expert_demo(seed, crowd, hidden, cfg, args.run).save(path)
    print(f"{args.episodes} expert demonstrations in {args.out} (hidden cost: {args.out / 'hidden.json'})")
    return 0


def _run_demos(args) -> int:
    if args.kind == "expert":
        return _run_expert(args)
    if args.kind == "pedestrians":
        demos = pedestrian_demos(args.log, args.session, args.period, args.duration, args.min_path, args.max_demos)
    else:
        demos = robot_demos(args.log, args.session, args.source, args.period, args.duration)
    if not demos:
        raise SogmError(f"no demonstration found in session {args.session} (try a shorter --duration)", args.log)
    args.out.mkdir(parents=True, exist_ok=True)
    for i, d in enumerate(demos):
        d.save(args.out / f"{args.kind}_{args.session}_{i:03d}.npz")
    print(f"{len(demos)} {args.kind} demonstrations ({sum(map(len, demos))} timesteps) in {args.out}")
    return 0


def learch_config(args) -> LearchConfig:
    """The LearchConfig of the flags, then --config, then --set."""
    fields = {"iterations": args.iterations, "hypothesis": args.hypothesis, "balanced": not args.unbalanced,
              "corridor": args.corridor, "filter_k": args.filter, "tree_features": args.tree_features}
    if args.features:
        fields["features"] = tuple(args.features)
    cfg = dataclasses.replace(LearchConfig(), **fields)
    return settings_from_args(cfg, args.config, args.set)


def _run_train(args) -> int:
    cfg = learch_config(args)
    demos = load_demos(args.demos)
    val = load_demos(args.val) if args.val else None
    model = train(demos, cfg, val)
    model.save(args.out)
    h = model.history
    print(f"margin loss, training: {h['train_loss'][0]:.3f} -> {h['train_loss'][-1]:.3f}"
          + (f"; validation: {h['val_loss'][0]:.3f} -> {h['val_loss'][-1]:.3f}" if val else ""))
    print(f"{model.settings['training']['timesteps']} timesteps, "
          f"{len(model.settings['training']['filtered'])} filtered; weights: "
          + ", ".join(f"{k} {v:+.2f}" for k, v in model.weight_dict().items()))
    print(f"learned cost: {args.out}")
    return 0


def _run_eval(args) -> int:
    model = LearnedCost.load(args.cost)
    cfg = apply_settings(LearchConfig(features=model.features), model.settings.get("learch", {}), args.cost)
    cfg = dataclasses.replace(cfg, planner=model.planner, risk=model.risk, **model.settings_for_space())
    files = demo_files(args.demos)
    per = {}
    examples = []
    for f in files:
        ex = prepare([load_demo(f)], cfg, progress=False)
        per[str(f)] = evaluate(model, ex, cfg)
        examples += ex
    scores = {"cost": str(args.cost), "margin_loss": evaluate(model, examples, cfg), "timesteps": len(examples),
              "per_demonstration": per}
    hidden = LearnedCost.load(args.hidden) if args.hidden else _hidden_of(files)
    if hidden is not None and set(hidden.features) <= set(cfg.features):
        scores["weight_correlation"] = weight_correlation(model, hidden)
        scores["cost_correlation"] = cost_correlation(model, hidden, examples, cfg)
    print(f"margin loss {scores['margin_loss']:.3f} on {len(examples)} timesteps of {len(files)} demonstrations"
          + (f"; correlation with the hidden cost: weights {scores['weight_correlation']:.3f}, "
             f"log-cost {scores['cost_correlation']:.3f}" if "weight_correlation" in scores else ""))
    if args.json:
        write_json(args.json, scores)
    return 0


def _hidden_of(files) -> LearnedCost | None:
    """The hidden cost of synthetic expert demonstrations, when they all share one."""
    hidden = {json.dumps(read_meta(f).get("hidden"), sort_keys=True) for f in files}
    if len(hidden) != 1:
        return None
    d = read_meta(files[0]).get("hidden")
    return None if d is None else LearnedCost.from_json(d, files[0])


def run(args) -> int:
    np.seterr(over="ignore", under="ignore")
    return {"demos": _run_demos, "train": _run_train, "eval": _run_eval}[args.action](args)
