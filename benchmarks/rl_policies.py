"""Trained policies side by side on the same navigation episodes (the fast 2D environment), with paired
bootstrap intervals: the forecast observation's effect, or checkpoints against each other.

    .venv/bin/python benchmarks/rl_policies.py hand=runs/rl/hand/policy.zip \
        linear=runs/rl/hand_linear/checkpoints/ppo_150000_steps.zip --against hand --episodes 60 --seed 10000 \
        [--out DIR]

A NAME=PATH is a policy.zip of `sogm rl train` (its json beside it) or one of its checkpoints (the training
folder's settings.json gives its environment). Prints the policies' table (success, collisions, time with
intervals), sogm.navigation.stats's paired comparison (collisions and times against --against, on the same
episodes) and the per-crowd table. --out writes each episode as `sogm nav` does (DIR/NAME/<seed>_<crowd>.json),
so benchmarks/nav_compare.py pairs them with planner folders.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def load(path: Path):
    """(model, EnvConfig) of a policy file or a training folder's checkpoint."""
    from sogm.core.errors import SogmError
    from sogm.rl.train import check_observation, env_from_settings, load_model, load_policy

    if path.with_suffix(".json").is_file():
        return load_policy(path)
    settings = path.parent.parent / "settings.json"
    if path.parent.name != "checkpoints" or not settings.is_file():
        raise SogmError("neither a policy with its json nor a checkpoint of a training folder", path)
    try:
        cfg = env_from_settings(json.loads(settings.read_text())["env"], settings)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise SogmError(f"not a training folder's settings ({type(e).__name__}: {e})", settings) from None
    model = load_model(path)
    check_observation(model, cfg, path)
    return model, cfg


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="+", metavar="NAME=PATH")
    p.add_argument("--against", help="the row the others are paired against (default: the first)")
    p.add_argument("--episodes", type=int, default=60)
    p.add_argument("--seed", type=int, default=10000, help="first episode seed (sogm nav's test split: 10000)")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    import torch

    from sogm.core.io import write_json
    from sogm.navigation.runner import episode_plan
    from sogm.navigation.stats import compare_table, crowd_table
    from sogm.rl.evaluate import evaluate, summary, table

    torch.set_num_threads(1)
    plan = episode_plan(a.episodes, a.seed)
    rows = {}
    for spec in a.policies:
        name, _, path = spec.partition("=")
        model, cfg = load(Path(path))
        rows[name] = evaluate(model, cfg, plan, name)
        if a.out:
            for r in rows[name]:
                write_json(a.out / name / f"{r.seed:04d}_{r.crowd}.json", asdict(r))
    against = a.against or next(iter(rows))
    text = "\n\n".join([table({k: summary(v) for k, v in rows.items()}), compare_table(rows, [against]),
                        crowd_table(rows)])
    print(f"{len(plan)} episodes from seed {a.seed}\n\n{text}")
    if a.out:
        (a.out / "tables.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
