"""Reward search: Eureka's loop (propose rewards, train each briefly, score, reflect, propose again) over the
weights and thresholds of sogm.rl.rewards, with CMA-ES (the `cma` package) as the default proposer.

A candidate is a RewardConfig. Each is trained for `steps` PPO steps (sogm.rl.train, its own resumable folder
DIR/candidates/<id>/) and evaluated in the fast environment on the choice split's episodes (seeds from
`seed`, 0 by default, never the test seeds from 10000). Its task fitness, whatever reward it was trained on:

    fitness = success share - 0.5 x share of episodes with a contact - 0.1 x mean time to finish / time limit

(failed episodes count the time limit). Its reflection, Eureka's per-term statistics, is what each reward term
summed to per training episode: the mean over each fifth of the training, and the min, mean and max, with the
success rate alongside. DIR/search.json holds every candidate and is rewritten as each one
ends; a rerun resumes: finished candidates are kept, unfinished ones resume from their checkpoints. With
`workers` > 1 a generation's candidates train side by side, one process each (a candidate's result does not
depend on where it ran: each is seeded by the PPO settings alone).

The proposer is an interface (Proposer.propose(history, n) -> n reward dicts). CMAProposer rebuilds its CMA-ES
state from the history, so that it too resumes; a proposer backed by an LLM would read the same history (its
"reflection" entries) and return reward dicts, or code for new terms.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.io import write_json
from sogm.core.settings import apply_settings
from sogm.navigation.runner import episode_plan
from sogm.rl.config import EnvConfig, RewardConfig
from sogm.rl.evaluate import evaluate, summary
from sogm.rl.rewards import TERMS
from sogm.rl.train import PPOConfig, load_policy, train

# the searched fields and their ranges; a weight under OFF of its range is 0: the term is left out
SPACE = {"progress": (0.0, 5.0), "proximity": (0.0, 5.0), "proximity_range": (0.3, 1.5), "goal": (0.0, 50.0),
         "collision": (0.0, 50.0), "still": (0.0, 0.5), "time": (0.0, 0.1), "social": (0.0, 2.0),
         "social_distance": (0.1, 1.5)}
OFF = 0.05
PROPOSERS = ("cma", "random")


@dataclass(frozen=True)
class SearchConfig:
    generations: int = 3
    population: int = 4  # candidates per generation
    steps: int = 30_000  # PPO steps per candidate
    episodes: int = 30  # fitness episodes
    seed: int = 0  # first fitness episode seed (sogm nav's choice split: 0-203)
    proposer: str = "cma"
    sigma: float = 0.25  # CMA-ES's initial step, in the unit cube of SPACE
    proposer_seed: int = 1


def to_unit(reward: dict) -> list[float]:
    return [float((reward[k] - lo) / (hi - lo)) for k, (lo, hi) in SPACE.items()]


def from_unit(x) -> dict:
    """A point of the unit cube -> reward fields (weights under OFF of their range switched off)."""
    out = {}
    for v, (k, (lo, hi)) in zip(np.clip(np.asarray(x, float), 0.0, 1.0), SPACE.items()):
        off = k in TERMS and v < OFF
        out[k] = 0.0 if off else round(float(lo + v * (hi - lo)), 6)
    return out


class Proposer(Protocol):
    def propose(self, history: list[dict], n: int) -> list[dict]:
        """n new candidates' reward fields, from the finished candidates (search.json's records)."""


class CMAProposer:
    """CMA-ES over SPACE's unit cube, started at the hand reward (RewardConfig's defaults), maximising fitness.
    Its state is rebuilt from the history by replaying every finished generation (ask, then tell the recorded
    points and fitness), so a resumed search proposes what an unbroken one would."""

    def __init__(self, sigma: float = 0.25, seed: int = 1):
        self.sigma, self.seed = sigma, seed

    def propose(self, history: list[dict], n: int) -> list[dict]:
        import cma  # only the search needs it

        x0 = to_unit(asdict(RewardConfig()))
        es = cma.CMAEvolutionStrategy(x0, self.sigma, {"bounds": [0.0, 1.0], "popsize": n, "seed": self.seed,
                                                       "verbose": -9})
        gens = sorted({h["generation"] for h in history})
        for g in gens:
            done = [h for h in history if h["generation"] == g]
            if len(done) != n:
                break  # a generation of another size: propose from what was told so far
            es.ask()
            es.tell([np.array(h["x"]) for h in done], [-h["fitness"] for h in done])
        xs = es.ask()
        if not history:  # the first generation measures the hand reward itself on the same budget
            xs[0] = np.array(x0)
        # CMA-ES is told the points it sampled, not the rewards' rounded and switched-off fields
        self.last_points = [[float(v) for v in x] for x in xs]
        return [from_unit(x) for x in xs]


class RandomProposer:
    """Uniform points of SPACE's unit cube (the hand reward first): a baseline for CMA-ES."""

    def __init__(self, seed: int = 1):
        self.seed = seed

    def propose(self, history: list[dict], n: int) -> list[dict]:
        rng = np.random.default_rng([self.seed, len(history)])
        out = [from_unit(rng.random(len(SPACE))) for _ in range(n)]
        if not history:
            out[0] = {k: asdict(RewardConfig())[k] for k in SPACE}
        return out


def make_proposer(cfg: SearchConfig) -> Proposer:
    if cfg.proposer not in PROPOSERS:
        raise SogmError(f"proposer must be one of {', '.join(PROPOSERS)}, got {cfg.proposer!r}")
    return CMAProposer(cfg.sigma, cfg.proposer_seed) if cfg.proposer == "cma" else RandomProposer(cfg.proposer_seed)


def fitness(s: dict, time_limit: float, results) -> float:
    """The task fitness of an evaluation summary (module docstring)."""
    times = np.mean([r.time_to_finish for r in results])
    return s["success_rate"] / 100.0 - 0.5 * s["episodes_with_contact"] / 100.0 - 0.1 * times / time_limit


def reflection(episodes_log: Path) -> dict:
    """Per reward term (and success): its per-episode sum's mean over each fifth of the training,
    and its min, mean and max: what Eureka feeds back to its proposer."""
    rows = [json.loads(line) for line in Path(episodes_log).read_text().splitlines() if line.strip()]
    if not rows:
        return {}
    series = {t: [r["terms"][t] for r in rows] for t in TERMS}
    series["success"] = [float(r["success"]) for r in rows]
    out = {}
    for name, v in series.items():
        v = np.asarray(v, float)
        chunks = [float(c.mean()) for c in np.array_split(v, min(5, len(v)))]
        out[name] = {"by_fifth": [round(c, 4) for c in chunks], "min": float(v.min()), "mean": float(v.mean()),
                     "max": float(v.max())}
    out["episodes"] = len(rows)
    return out


def _read_state(path: Path, settings: dict) -> list[dict]:
    if not path.exists():
        return []
    try:
        state = json.loads(path.read_text())
        records, recorded = state["candidates"], state["settings"]
        if not all(isinstance(r, dict) and {"id", "generation", "reward", "x", "fitness"} <= set(r) for r in records):
            raise ValueError("a candidate lacks id, generation, reward, x or fitness")
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise SogmError(f"corrupt search state ({type(e).__name__}: {e}); delete it to start again", path) from None
    if recorded != settings:
        raise SogmError("this search ran with other settings; choose a new --out or delete it", path)
    return records


def run_search(out: Path, cfg: SearchConfig, env: EnvConfig, ppo: PPOConfig | None = None,
               progress: bool = True, workers: int = 1) -> dict:
    """The search (module docstring); -> the best candidate's record. Resumable."""
    if cfg.generations < 1 or cfg.population < 2 or cfg.steps < 1 or cfg.episodes < 1:
        raise SogmError(f"search needs generations >= 1, population >= 2, steps and episodes >= 1, got {cfg}")
    if workers < 1:
        raise SogmError(f"workers must be >= 1, got {workers}")
    out, ppo = Path(out), ppo or PPOConfig()
    settings = json.loads(json.dumps({"search": asdict(cfg), "env": asdict(env), "ppo": asdict(ppo)}))
    state_path = out / "search.json"
    records = _read_state(state_path, settings)
    proposer, plan = make_proposer(cfg), episode_plan(cfg.episodes, cfg.seed, tuple(env.crowds))
    bar = tqdm(total=cfg.generations * cfg.population, desc="reward search", unit="candidate", disable=not progress)
    for g in range(cfg.generations):
        gen = [r for r in records if r["generation"] == g]
        if not gen:  # propose the generation and record it before training any of it
            finished = [r for r in records if r.get("fitness") is not None]
            rewards = proposer.propose(finished, cfg.population)
            xs = getattr(proposer, "last_points", None) or [to_unit({**asdict(RewardConfig()), **rw}) for rw in rewards]
            gen = [{"id": len(records) + i, "generation": g, "reward": rw, "x": x, "fitness": None}
                   for i, (rw, x) in enumerate(zip(rewards, xs))]
            records += gen
            write_json(state_path, {"settings": settings, "candidates": records})
        bar.update(sum(r["fitness"] is not None for r in gen))
        for rec, result in _run_candidates([r for r in gen if r["fitness"] is None], out, cfg, env, ppo, plan,
                                           workers):
            rec.update(result)
            write_json(state_path, {"settings": settings, "candidates": records})
            bar.update()
    bar.close()
    best = max((r for r in records if r["fitness"] is not None), key=lambda r: r["fitness"])
    write_json(out / "best.json", best)
    return best


def _run_candidates(todo: list[dict], out: Path, cfg: SearchConfig, env: EnvConfig, ppo: PPOConfig, plan,
                    workers: int):
    """Yield (record, its results) as each candidate of `todo` finishes, `workers` at a time."""
    if workers == 1 or len(todo) < 2:
        for rec in todo:
            yield rec, _run_candidate(out, rec, cfg, env, ppo, plan)
        return
    # one BLAS thread per worker process (they read it as they start); the parent's setting is put back after
    before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        # spawn: torch and pyrvo state is not fork-safe
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn")) as pool:
            jobs = {pool.submit(_run_candidate, out, rec, cfg, env, ppo, plan): rec for rec in todo}
            for job in as_completed(jobs):
                yield jobs[job], job.result()
    finally:
        if before is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = before


def _run_candidate(out: Path, rec: dict, cfg: SearchConfig, env: EnvConfig, ppo: PPOConfig, plan) -> dict:
    """Train one candidate and evaluate it: -> the fields its record gets (fitness, summary, reflection, policy)."""
    reward = apply_settings(RewardConfig(), rec["reward"], "search candidate")
    env_c = dataclasses.replace(env, reward=reward)
    folder = out / "candidates" / f"{rec['id']:03d}"
    policy = train(folder, env_c, cfg.steps, ppo, checkpoint_every=max(cfg.steps // 2, 1), progress=False)
    model, _ = load_policy(policy)
    results = evaluate(model, env_c, plan, f"candidate {rec['id']}", progress=False)
    s = summary(results)
    return {"fitness": fitness(s, env.time_limit, results), "success_rate": s["success_rate"],
            "episodes_with_contact": s["episodes_with_contact"], "collision_ratio": s["collision_ratio"],
            "time_to_finish": s["time_to_finish"], "policy": str(policy),
            "reflection": reflection(folder / "episodes.jsonl")}
