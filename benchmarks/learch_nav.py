"""A learned cost in closed loop (the paper's Table 1): the robot planning through the cost that dynamic LEARCH
learned from synthetic experts, against the hand-set cost, on the same navigation episodes.

    .venv/bin/python benchmarks/learch_nav.py --out OUT [--cost FILE] [--episodes 24 --seed 10000
                                              --predictor linsogm --workers 2 --knowledge exact]

The learned cost: --cost FILE, or OUT/learned.json, learned when missing by

    sogm learch demos expert --out OUT/demos/train --episodes 8 --seed 1000 ...   (benchmarks/learch.py's experts)
    sogm learch demos expert --out OUT/demos/val --episodes 4 --seed 1500 ...
    sogm learch train OUT/demos/train --val OUT/demos/val --out OUT/learned.json

(demonstrations already under OUT/demos, e.g. benchmarks/learch.py's, are reused). Both costs run the same
episodes (seeds from --seed, the crowd level cycling with the seed; the navigation test seeds start at 10000,
scripts/make_data.sh), resumable under OUT/handset/ and OUT/learned/ (`sogm nav`'s layout). --knowledge exact (the
default) gives the robot the simulator's map and pose (NavConfig map_source, pose_source "true"): the ablation
that keeps the episodes affordable; "own" its annotated map and lidar localisation.

Prints and writes OUT/table.md and OUT/summary.json: per cost, success, the collision ratio with its bootstrap
interval, time to finish, path length, the smallest gap to people (and, as a reference, the experts' own hidden
cost planning the robot); and learned / hand-set as paired ratios with intervals (collisions over all episodes,
and their paired difference; time and path length over the episodes both reached), with the issue's acceptance:
at least as safe (the learned collision ratio within the hand-set's interval or below) and more efficient (time
or path length below 1).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

EXPERTS = ["--goal-distance", "7.0", "--predictor", "gtlinsogm", "--noise", "0.05", "--cost-noise", "0.2",
           "--detour-rate", "0.05", "--sight", "4.0"]  # benchmarks/learch.py's experts


def learned_cost(out: Path) -> Path:
    """OUT/learned.json, learned here with `sogm learch` from the experts' demonstrations when missing."""
    from sogm.cli import main as sogm

    path = out / "learned.json"
    if path.exists():
        return path
    for split, n, seed in (("train", 8, 1000), ("val", 4, 1500)):
        if len(list((out / "demos" / split).glob("*.npz"))) < n:
            assert sogm(["learch", "demos", "expert", "--out", str(out / "demos" / split), "--episodes", str(n),
                         "--seed", str(seed), *EXPERTS]) == 0
    t0 = time.perf_counter()
    assert sogm(["learch", "train", str(out / "demos" / "train"), "--val", str(out / "demos" / "val"),
                 "--out", str(path)]) == 0
    print(f"learned in {time.perf_counter() - t0:.0f} s", flush=True)
    return path


def hidden_cost(out: Path) -> Path:
    """OUT/hidden.json: the hidden cost that drove the experts (sogm.learch.experts.DEFAULT_HIDDEN)."""
    from sogm.learch.cost import LearnedCost
    from sogm.learch.experts import DEFAULT_HIDDEN

    path = out / "hidden.json"
    if not path.exists():
        LearnedCost.linear(DEFAULT_HIDDEN).save(path)
    return path


def both_reached(a: list, b: list) -> tuple[list, list]:
    """The episodes of a and b that both reached the goal, in a's order."""
    ok = {(r.seed, r.crowd) for r in a if r.success} & {(r.seed, r.crowd) for r in b if r.success}
    return [r for r in a if (r.seed, r.crowd) in ok], [r for r in b if (r.seed, r.crowd) in ok]


def row(name: str, rs: list) -> str:
    from sogm.navigation.stats import summarise

    s = summarise(rs)
    lo, hi = s["collision_ratio_ci95"]
    ok = [r for r in rs if r.success]
    gaps = np.array([r.min_person_gap for r in rs])
    return (f"| {name} | {len(rs)} | {s['success_rate']:.1f} | {s['collision_ratio']:.2f} ({lo:.2f}-{hi:.2f}) | "
            f"{sum(r.collision_ratio > 0 for r in rs)} | {s['risk_ratio']:.2f} | {s['time_to_finish']:.2f} | "
            f"{np.mean([r.path_length for r in ok]) if ok else float('nan'):.2f} | {np.nanmean(gaps):.2f} "
            f"({np.nanmin(gaps):.2f}) | {s['plan_ms']:.0f} |")


def paired_difference(a: list, b: list, key: str, n: int = 4000, seed: int = 0) -> tuple[float, float, float]:
    """mean(a.key - b.key) over the episodes both ran and its bootstrap interval (episodes resampled in pairs):
    defined where b's mean is 0, as a ratio is not."""
    bk = {(r.seed, r.crowd): getattr(r, key) for r in b}
    d = np.array([getattr(r, key) - bk[(r.seed, r.crowd)] for r in a if (r.seed, r.crowd) in bk])
    means = d[np.random.default_rng(seed).integers(0, len(d), (n, len(d)))].mean(1)
    return float(d.mean()), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def compare(hand: list, learned: list, name: str = "learned") -> tuple[list[str], dict]:
    """The paired ratios `name` / hand-set and the acceptance."""
    from sogm.navigation.stats import paired_ratio, paired_time_ratio, summarise

    coll = paired_ratio(learned, hand, "collision_ratio")
    diff = paired_difference(learned, hand, "collision_ratio")
    t = paired_time_ratio(learned, hand)
    a, b = both_reached(learned, hand)
    length = paired_ratio(a, b, "path_length")
    sh, sl = summarise(hand), summarise(learned)
    safe = sl["collision_ratio"] <= sh["collision_ratio_ci95"][1]
    efficient = t[0] < 1 or length[0] < 1
    lines = [f"- {name} / hand-set, paired over the episodes: collisions {coll[0]:.2f}x "
             f"({coll[1]:.2f}-{coll[2]:.2f}; inf or nan where the hand-set's are 0), collision ratio {name} - "
             "hand-set "
             f"{diff[0]:+.2f} percentage points ({diff[1]:+.2f} to {diff[2]:+.2f}); "
             f"time to finish {t[0]:.3f}x ({t[1]:.3f}-{t[2]:.3f}, {t[3]} episodes both reached); path length "
             f"{length[0]:.3f}x ({length[1]:.3f}-{length[2]:.3f}, the same episodes)",
             f"- acceptance ({name}): at least as safe ({name} collisions {sl['collision_ratio']:.2f} % within the "
             "hand-set's "
             f"interval {sh['collision_ratio_ci95'][0]:.2f}-{sh['collision_ratio_ci95'][1]:.2f} % or below): "
             f"{'met' if safe else 'not met'}; more efficient (time or path length below 1x): "
             f"{'met' if efficient else 'not met'}"]
    ratios = {"collision": coll, "collision_difference": diff, "time": t, "path_length": length, "safe": bool(safe),
              "efficient": bool(efficient)}
    return lines, ratios


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cost", type=Path, help="a learned cost (default: OUT/learned.json, learned when missing)")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=10000, help="first episode seed (the test seeds start at 10000)")
    ap.add_argument("--predictor", default="linsogm")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--knowledge", choices=("exact", "own"), default="exact")
    ap.add_argument("--no-hidden", action="store_true",
                    help="leave out the reference row of the experts' own hidden cost (DEFAULT_HIDDEN)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sogm.core.io import write_json, write_text
    from sogm.learch.nav import with_learned_cost
    from sogm.navigation.config import NavConfig
    from sogm.navigation.runner import episode_plan, run_many

    t0 = time.perf_counter()
    cost = args.cost or learned_cost(args.out)
    exact = args.knowledge == "exact"
    cfg = NavConfig(map_source="true" if exact else "annotation", pose_source="true" if exact else "lidar")
    plan = episode_plan(args.episodes, args.seed)
    cache = args.out / "maps"
    hand = run_many(args.predictor, plan, cfg, args.out / "handset", workers=args.workers, map_cache=cache)
    learned_cfg, planner = with_learned_cost(cfg, cost)
    learned = run_many(args.predictor, plan, learned_cfg, args.out / "learned", workers=args.workers,
                       map_cache=cache, planner=planner)
    rows = [row("hand-set cost", hand), row(f"learned ({cost.name})", learned)]
    extra, ratios = compare(hand, learned)
    if not args.no_hidden:  # what the demonstrators themselves would do: the learned cost's target
        hidden_cfg, hidden_planner = with_learned_cost(cfg, hidden_cost(args.out))
        hidden = run_many(args.predictor, plan, hidden_cfg, args.out / "hidden", workers=args.workers,
                          map_cache=cache, planner=hidden_planner)
        rows.append(row("the experts' hidden cost", hidden))
        extra += compare(hand, hidden, "hidden")[0][:1]
    head = (f"| {args.predictor}, {args.episodes} episodes from seed {args.seed} | episodes | success % | collision "
            "ratio % (95 % interval) | episodes with a contact | risk ratio % | time to finish s | path length m "
            "(reached) | min gap to people m, mean (worst) | replan ms |")
    lines = [head, "|" + "---|" * 10, *rows, ""]
    weights = json.loads(Path(cost).read_text())
    named = zip(weights["weight_names"], weights["weights"])
    lines += extra + ["- learned weights: " + ", ".join(f"{n} {w:+.2f}" for n, w in named),
                      f"- map, pose: {cfg.map_source}, {cfg.pose_source}; {time.perf_counter() - t0:.0f} s wall here, "
                      f"load {os.getloadavg()[0]:.1f}"]
    text = "\n".join(lines)
    print(text)
    write_text(args.out / "table.md", text + "\n")
    write_json(args.out / "summary.json", {"cost": str(cost), "ratios": ratios, "args": {k: str(v) for k, v in
                                                                                        vars(args).items()}})


if __name__ == "__main__":
    main()
