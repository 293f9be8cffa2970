"""`sogm rl train | eval | search`: learned navigation policies (PPO on the fast 2D environment; docs/rl.md).

    sogm rl train --out DIR --steps N [--checkpoint-every K] [--envs 4] [--forecast none|linear|oracle]
                  [--drive diff|holonomic] [--config FILE] [--set section.field=value ...]
    sogm rl eval --policy DIR/policy.zip [--episodes 60 --seed 10000] [--checkpoints] [--out EVAL]
    sogm rl search --out DIR [--generations 3 --population 4 --steps 30000 --episodes 30 --seed 0] [--workers 2]

Settings: the flags set the common EnvConfig fields; --config FILE and --set section.field=value (e.g. --set
reward.goal=20 --set robot.v_max=2.0) reach every field, after the flags. `sogm nav --policy P.zip` runs a
policy in the full 3D simulator.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import asdict
from pathlib import Path

from sogm.commands import add_settings_arguments
from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.core.settings import settings_from_args
from sogm.navigation.config import CROWD_LEVELS
from sogm.navigation.runner import episode_plan
from sogm.rl.config import DRIVES, FORECASTS, EnvConfig
from sogm.rl.evaluate import evaluate, plot_success, summary, table
from sogm.rl.full_sim import policy_name
from sogm.rl.search import PROPOSERS, SearchConfig, run_search
from sogm.rl.train import PPOConfig, check_observation, checkpoints, load_model, load_policy, train


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    t = sub.add_parser("train", help="train a PPO policy (resumes from DIR's latest checkpoint)")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--steps", type=int, required=True, help="environment steps in all (a resumed run counts on)")
    t.add_argument("--checkpoint-every", type=int, default=50_000)
    _env_arguments(t)
    e = sub.add_parser("eval", help="a policy on navigation episodes (fast 2D), with bootstrap intervals")
    e.add_argument("--policy", type=Path, required=True, help="a policy.zip written by sogm rl train")
    e.add_argument("--episodes", type=int, default=60)
    e.add_argument("--seed", type=int, default=10000, help="first episode seed (sogm nav's test episodes: 10000)")
    e.add_argument("--crowd", nargs="+", default=list(CROWD_LEVELS), choices=CROWD_LEVELS)
    e.add_argument("--checkpoints", action="store_true",
                   help="also evaluate every checkpoint beside the policy: OUT/success_vs_steps.png")
    e.add_argument("--out", type=Path, help="folder for table.md, summary.json and per-episode json "
                                            "(default: beside the policy, eval_<seed>)")
    s = sub.add_parser("search", help="search reward weights: short trainings scored by a task fitness (resumable)")
    s.add_argument("--out", type=Path, required=True)
    for f in dataclasses.fields(SearchConfig):
        if f.name not in ("proposer",):
            s.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                           help=f"SearchConfig.{f.name}")
    s.add_argument("--proposer", choices=PROPOSERS, default=SearchConfig.proposer)
    s.add_argument("--workers", type=int, default=1, help="candidates trained side by side, one process each")
    _env_arguments(s)


def _env_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--envs", type=int, default=PPOConfig.envs, help="environments stepped together")
    p.add_argument("--ppo-seed", type=int, default=PPOConfig.seed)
    p.add_argument("--forecast", choices=FORECASTS, default="none", help="the forecast observation's source")
    p.add_argument("--drive", choices=DRIVES, default="diff")
    add_settings_arguments(p, "EnvConfig")


def _env_config(args: argparse.Namespace) -> EnvConfig:
    cfg = EnvConfig()
    cfg = dataclasses.replace(cfg, forecast=dataclasses.replace(cfg.forecast, source=args.forecast),
                              robot=dataclasses.replace(cfg.robot, drive=args.drive))
    return settings_from_args(cfg, args.config, args.set)


def _eval(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise SogmError(f"--episodes must be >= 1, got {args.episodes}")
    model, cfg = load_policy(args.policy)
    plan = episode_plan(args.episodes, args.seed, tuple(args.crowd))
    out = args.out or args.policy.parent / f"eval_{args.seed}"
    name = policy_name(args.policy)
    results = evaluate(model, cfg, plan, name)
    for r in results:
        write_json(out / name / f"{r.seed:04d}_{r.crowd}.json", asdict(r))
    summaries = {name: summary(results)}
    if args.checkpoints:
        summaries.update(_checkpoint_curve(args.policy, cfg, plan, out))
    text = table(summaries)
    write_text(out / "table.md", text + "\n")
    write_json(out / "summary.json", summaries)
    print(text)
    print(f"wrote {out / 'table.md'}, summary.json and per-episode json under {out / name}")
    return 0


def _checkpoint_curve(policy: Path, cfg: EnvConfig, plan, out: Path) -> dict:
    """Every checkpoint of the policy's training folder on the same episodes: success vs training steps."""
    found = checkpoints(policy.parent / "checkpoints")
    if not found:
        raise SogmError("no checkpoints beside the policy (DIR/checkpoints/ppo_<steps>_steps.zip)", policy.parent)
    rows, curve = {}, []
    for steps, ckpt in found:
        model = load_model(ckpt)
        check_observation(model, cfg, ckpt)
        s = summary(evaluate(model, cfg, plan, f"checkpoint {steps}"))
        rows[f"checkpoint {steps}"] = s
        curve.append((steps, s["success_rate"], *s["success_ci95"]))
    plot_success(curve, out / "success_vs_steps.png", f"{policy_name(policy)}: {len(plan)} episodes from seed "
                                                         f"{plan[0][0]}, last checkpoint {found[-1][0]}")
    return rows


def run(args: argparse.Namespace) -> int:
    if args.action == "eval":
        return _eval(args)
    if args.envs < 1:
        raise SogmError(f"--envs must be >= 1, got {args.envs}")
    cfg = _env_config(args)
    ppo = dataclasses.replace(PPOConfig(), envs=args.envs, seed=args.ppo_seed)
    if args.action == "train":
        policy = train(args.out, cfg, args.steps, ppo, args.checkpoint_every)
        print(f"wrote {policy} (and {policy.with_suffix('.json').name}); TensorBoard: tensorboard --logdir "
              f"{args.out / 'tb'}")
        return 0
    search = SearchConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SearchConfig)})
    best = run_search(args.out, search, cfg, ppo, workers=args.workers)
    print(f"best candidate {best['id']}: fitness {best['fitness']:.3f}, success {best['success_rate']:.1f} %, "
          f"policy {best['policy']}; all candidates in {args.out / 'search.json'}")
    return 0
