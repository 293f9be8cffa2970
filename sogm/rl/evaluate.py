"""A trained policy on navigation episodes in the fast 2D environment, measured as `sogm nav` measures its
planners (sogm.navigation.episode.EpisodeResult), with bootstrap intervals (sogm.navigation.stats).

Evaluation episodes run to the goal or the time limit: a collision is counted (the collision ratio is the % of
steps with the robot's disc overlapping a person, as in `sogm nav`) and the episode goes on. The policy acts on
its mean action (deterministic).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.io import atomic_path
from sogm.navigation.episode import EpisodeResult
from sogm.navigation.stats import bootstrap_mean_ci, summarise
from sogm.rl.config import EnvConfig
from sogm.rl.env import NavEnv


def eval_config(cfg: EnvConfig) -> EnvConfig:
    """The policy's environment as evaluation runs it: collisions do not end episodes, one episode in memory."""
    return dataclasses.replace(cfg, terminate_on_collision=False, cache=1)


def run_policy(model, env: NavEnv, episode: tuple[int, str], name: str) -> EpisodeResult:
    """One episode of `model` (an SB3 policy) in `env` -> sogm nav's EpisodeResult (the policy's step time as its
    plan_ms, one "replan" a step; the policy knows the true pose and world: map and pose source "true")."""
    obs, _ = env.reset(options={"episode": episode})
    spent, info = 0.0, {}
    while True:
        t0 = time.perf_counter()
        action, _ = model.predict(obs, deterministic=True)
        spent += time.perf_counter() - t0
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    m = info["measures"]
    return EpisodeResult(m["seed"], m["crowd"], name, m["people"], m["success"], m["time_to_finish"],
                         m["collision_ratio"], m["risk_ratio"], m["stopped_ratio"], m["static_contact_ratio"],
                         m["path_length"], m["steps"], 1e3 * spent / max(m["steps"], 1), m["contacts"])


def evaluate(model, cfg: EnvConfig, plan: list[tuple[int, str]], name: str = "ppo",
             progress: bool = True) -> list[EpisodeResult]:
    env = NavEnv(eval_config(cfg), plan)
    env.reset(seed=0)
    return [run_policy(model, env, ep, name) for ep in tqdm(plan, desc=f"eval {name}", unit="ep",
                                                             disable=not progress)]


def summary(results: list[EpisodeResult]) -> dict:
    """sogm.navigation.stats.summarise plus bootstrap intervals of the success rate and the time to finish, and
    the share of episodes with any contact."""
    s = summarise(results)
    s["success_ci95"] = tuple(100.0 * v for v in bootstrap_mean_ci([float(r.success) for r in results]))
    s["time_to_finish_ci95"] = bootstrap_mean_ci([r.time_to_finish for r in results if r.success])
    s["episodes_with_contact"] = 100.0 * float(np.mean([r.collision_ratio > 0 for r in results]))
    return s


def table(summaries: dict[str, dict]) -> str:
    lines = ["| policy | episodes | success % (95 % interval) | collision ratio % (95 % interval) | episodes with a "
             "contact % | time to finish s (95 % interval) | wall contact % | time stopped % | policy ms a step |",
             "|" + "---|" * 9]
    for name, s in summaries.items():
        (a, b), (c, d), (e, f) = s["success_ci95"], s["collision_ratio_ci95"], s["time_to_finish_ci95"]
        lines.append(f"| {name} | {s['episodes']} | {s['success_rate']:.1f} ({a:.1f}-{b:.1f}) | "
                     f"{s['collision_ratio']:.2f} ({c:.2f}-{d:.2f}) | {s['episodes_with_contact']:.1f} | "
                     f"{s['time_to_finish']:.2f} ({e:.2f}-{f:.2f}) | {s['static_contact_ratio']:.2f} | "
                     f"{s['stopped_ratio']:.1f} | {s['plan_ms']:.2f} |")
    return "\n".join(lines)


def plot_success(curve: list[tuple[int, float, float, float]], path: Path, title: str = "") -> None:
    """Success % (with its 95 % interval) against training steps: curve rows (steps, success, low, high)."""
    import matplotlib  # slow to import, and only the plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = np.array(sorted(curve), float).reshape(-1, 4)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.fill_between(c[:, 0], c[:, 2], c[:, 3], alpha=0.25, label="95 % interval")
    ax.plot(c[:, 0], c[:, 1], marker="o", label="success")
    ax.set_xlabel("training steps")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
