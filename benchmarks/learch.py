"""Dynamic LEARCH on synthetic experts: the paper's offline experiments, on the SOGM costmaps.

    .venv/bin/python benchmarks/learch.py --out runs/learch [--train 8 --val 4 --iterations 8 --workers 2]

Synthetic experts (sogm.learch.experts) drive simulated episodes with the project's planner through a hidden
log-linear cost (DEFAULT_HIDDEN), with velocity noise, a random log-cost field at every replan, imagined
obstacles now and then (detours) and a sight limit (people appear: mid-course replans). Training and held-out
episodes have disjoint seeds. Every configuration learns from the same prepared timesteps; the tables give the
margin loss (the share of demonstrated states a plan misses by more than the tolerance) on the training
timesteps and on the held-out ones, and how well the learned cost correlates with the hidden one (its weights,
without the constant, and its log-cost over the held-out visible states):

    1. learning curves, balanced vs unbalanced projection (on the whole grid, and with a visible range)
    2. validation loss vs the corridor width
    3. with vs without filtering ~10 % of the timesteps (training loss on the kept ones)
    4. validation loss vs the number of regression-tree features
Plots go to --out (PNG), the tables to stdout and --out/tables.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

EXAMPLES: dict = {}  # the prepared timesteps, shared with forked workers


def make_demos(out: Path, n: int, seed: int, args) -> list:
    from sogm.learch.cost import LearnedCost
    from sogm.learch.demos import load_demo
    from sogm.learch.experts import DEFAULT_HIDDEN, ExpertConfig, expert_demo

    hidden = LearnedCost.linear(DEFAULT_HIDDEN)
    cfg = ExpertConfig(predictor=args.predictor, goal_distance=args.goal_distance, noise=args.noise,
                       cost_noise=args.cost_noise, detour_rate=args.detour_rate, sight=args.sight)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        s, crowd = seed + i, ("MEDIUM", "HIGH")[i % 2]
        path = out / f"expert_{s:04d}_{crowd}.npz"
        if not path.exists():
            expert_demo(s, crowd, hidden, cfg).save(path)
        paths.append(path)
    return [load_demo(p) for p in paths]


def run_job(job: dict) -> dict:
    """One configuration: learn (optionally filtered), then score. job: name, config fields, curves, filter."""
    from sogm.learch.config import LearchConfig
    from sogm.learch.cost import LearnedCost
    from sogm.learch.experts import DEFAULT_HIDDEN
    from sogm.learch.train import cost_correlation, evaluate, filter_examples, learn, weight_correlation

    t0 = time.perf_counter()
    cfg = dataclasses.replace(LearchConfig(), **job["config"])
    key = job.get("examples", "base")
    train, val = EXAMPLES[key]
    kept, dropped = (filter_examples(train, cfg, progress=False) if cfg.filter_k is not None else (train, []))
    model = learn(kept, cfg, val if job.get("curves") else None, progress=False)
    hidden = LearnedCost.linear(DEFAULT_HIDDEN, features=cfg.features)
    out = {"name": job["name"], "train_loss": evaluate(model, kept, cfg), "train_loss_all": evaluate(model, train, cfg),
           "val_loss": evaluate(model, val, cfg), "history": model.history, "weights": model.weight_dict(),
           "weight_corr": weight_correlation(model, hidden), "cost_corr": cost_correlation(model, hidden, val, cfg),
           "dropped": len(dropped), "timesteps": len(train), "seconds": time.perf_counter() - t0}
    if dropped:
        out["flag_share_dropped"] = float(np.mean([e.flag for e in dropped]))
        out["flag_share_all"] = float(np.mean([e.flag for e in train]))
        out["gap_dropped"] = float(np.nanmean([e.gap for e in dropped]))
        out["gap_kept"] = float(np.nanmean([e.gap for e in kept]))
    return out


def jobs(args) -> list[dict]:
    base = {"iterations": args.iterations, "margin": args.margin}
    out = [{"name": "balanced", "config": base, "curves": True},
           {"name": "unbalanced", "config": {**base, "balanced": False}, "curves": True},
           {"name": f"balanced, {args.visible_range} m", "config": {**base, "visible_range": args.visible_range},
            "curves": True, "examples": "range"},
           {"name": f"unbalanced, {args.visible_range} m", "examples": "range", "curves": True,
            "config": {**base, "visible_range": args.visible_range, "balanced": False}}]
    out += [{"name": f"corridor {w}", "config": {**base, "corridor": w}} for w in args.corridors]
    out += [{"name": "filtered", "config": {**base, "filter_k": args.filter_k, "filter_max": args.filter_share,
                                            "filter_iterations": args.filter_iterations}}]
    # one tree feature per iteration from the first, so that every configuration runs the same iterations
    out += [{"name": f"trees {n}", "config": {**base, "tree_features": n, "tree_every": 1}} for n in args.trees if n]
    return out


def table(rows: list[list], head: list[str]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def report(results: dict, args, reference: dict) -> str:
    from sogm.learch.experts import DEFAULT_HIDDEN

    r = results
    fmt = lambda n: [n, r[n]["train_loss"], r[n]["val_loss"], r[n]["weight_corr"], r[n]["cost_corr"]]  # noqa: E731
    head = ["configuration", "train loss", "validation loss", "weight corr", "log-cost corr"]
    out = [f"hidden cost itself: train loss {reference['train']:.3f}, validation loss {reference['val']:.3f} "
           f"({reference['n_train']} / {reference['n_val']} timesteps; flagged detours {reference['flags']:.1%})"]
    names = ["balanced", "unbalanced", f"balanced, {args.visible_range} m", f"unbalanced, {args.visible_range} m"]
    out += ["\n1. balanced vs unbalanced projection", table([fmt(n) for n in names], head)]
    curves = [[i] + [r[n]["history"]["val_loss"][i] for n in names] for i in range(args.iterations + 1)]
    out += ["validation loss per iteration", table(curves, ["iteration"] + names)]
    corr = [fmt("balanced")[:1] + ["none"] + fmt("balanced")[1:]]
    corr += [[f"corridor {w}", w] + fmt(f"corridor {w}")[1:] for w in args.corridors]
    out += ["\n2. corridor width (m)", table(corr, ["configuration", "width"] + head[1:])]
    f = r["filtered"]
    rows = [["no filtering", r["balanced"]["train_loss"], r["balanced"]["val_loss"], 0, "", ""],
            ["filtered", f["train_loss"], f["val_loss"], f["dropped"] / f["timesteps"],
             f"{f.get('flag_share_dropped', 0):.2f} (all {f.get('flag_share_all', 0):.2f})",
             f"{f.get('gap_dropped', 0):.2f} (kept {f.get('gap_kept', 0):.2f})"]]
    out += ["\n3. filtering (training loss on the kept timesteps)",
            table(rows, ["", "train loss", "validation loss", "share dropped", "detour share", "plan gap (m)"])]
    trees = [[0] + fmt("balanced")[1:]] + [[n] + fmt(f"trees {n}")[1:] for n in args.trees if n]
    out += ["\n4. regression-tree features", table(trees, ["trees"] + head[1:])]
    names = list(r["balanced"]["weights"])
    rows = [["hidden"] + [float(DEFAULT_HIDDEN.get(n, 0.0)) for n in names]]
    rows += [[n] + [float(r[n]["weights"][k]) for k in names] for n in ("balanced", "unbalanced")]
    out += ["\nweights (log-cost per unit of feature)", table(rows, ["cost"] + names)]
    return "\n".join(out)


def plots(results: dict, args) -> None:
    import matplotlib  # lazy: only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = results
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    for n, style in (("balanced", "-"), ("unbalanced", "--"), (f"balanced, {args.visible_range} m", "-"),
                     (f"unbalanced, {args.visible_range} m", "--")):
        ax[0].plot(r[n]["history"]["val_loss"], style, label=n)
    ax[0].set(title="learning curves", xlabel="iteration", ylabel="validation loss")
    ax[0].legend(fontsize=7)
    widths = [-0.1] + list(args.corridors)
    ax[1].plot(widths, [r["balanced"]["val_loss"]] + [r[f"corridor {w}"]["val_loss"] for w in args.corridors], "o-")
    ax[1].set(title="corridor (-0.1: none)", xlabel="width (m)", ylabel="validation loss")
    names = ["balanced", "filtered"]
    x = np.arange(2)
    ax[2].bar(x - 0.2, [r[n]["train_loss"] for n in names], 0.4, label="train (kept)")
    ax[2].bar(x + 0.2, [r[n]["val_loss"] for n in names], 0.4, label="validation")
    ax[2].set(title="filtering", xticks=x, xticklabels=["all", "filtered"])
    ax[2].legend(fontsize=7)
    ns = [0] + [n for n in args.trees if n]
    ax[3].plot(ns, [r["balanced" if n == 0 else f"trees {n}"]["val_loss"] for n in ns], "o-")
    ax[3].set(title="tree features", xlabel="trees", ylabel="validation loss")
    fig.tight_layout()
    fig.savefig(args.out / "learch.png", dpi=110)


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--train", type=int, default=8, help="training episodes")
    ap.add_argument("--val", type=int, default=4, help="held-out episodes")
    ap.add_argument("--seed", type=int, default=1000, help="first training seed (held-out: seed + 500)")
    ap.add_argument("--goal-distance", type=float, default=7.0)
    ap.add_argument("--predictor", default="gtlinsogm")
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--cost-noise", type=float, default=0.2)
    ap.add_argument("--detour-rate", type=float, default=0.05)
    ap.add_argument("--sight", type=float, default=4.0)
    ap.add_argument("--iterations", type=int, default=8)
    ap.add_argument("--margin", type=float, default=0.5)
    ap.add_argument("--visible-range", type=float, default=2.5, help="the range of the second balance pair")
    ap.add_argument("--corridors", type=float, nargs="+", default=[0.0, 0.25, 0.5, 1.0])
    ap.add_argument("--filter-k", type=float, default=2.0)
    ap.add_argument("--filter-share", type=float, default=0.1)
    ap.add_argument("--filter-iterations", type=int, default=5)
    ap.add_argument("--trees", type=int, nargs="+", default=[1, 2, 4, 6])
    ap.add_argument("--workers", type=int, default=1, help="configurations learned at once (forked processes)")
    return ap.parse_args()


def main() -> None:
    args = parse()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sogm.learch.config import LearchConfig
    from sogm.learch.cost import LearnedCost
    from sogm.learch.experts import DEFAULT_HIDDEN
    from sogm.learch.train import evaluate, prepare

    t0 = time.perf_counter()
    train_demos = make_demos(args.out / "demos" / "train", args.train, args.seed, args)
    val_demos = make_demos(args.out / "demos" / "val", args.val, args.seed + 500, args)
    print(f"demonstrations: {time.perf_counter() - t0:.0f} s", flush=True)
    base = LearchConfig()
    for key, cfg in (("base", base), ("range", dataclasses.replace(base, visible_range=args.visible_range))):
        EXAMPLES[key] = (prepare(train_demos, cfg, progress=False), prepare(val_demos, cfg, progress=False))
    train, val = EXAMPLES["base"]
    hidden = LearnedCost.linear(DEFAULT_HIDDEN, features=base.features)
    reference = {"train": evaluate(hidden, train, base), "val": evaluate(hidden, val, base), "n_train": len(train),
                 "n_val": len(val), "flags": float(np.mean([e.flag for e in train]))}
    print(f"features: {time.perf_counter() - t0:.0f} s", flush=True)
    todo = jobs(args)
    done = []
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("fork")) as pool:
            for d in pool.map(run_job, todo):
                done.append(d)
                print(f"  {d['name']}: {d['seconds']:.0f} s", flush=True)
    else:
        for j in todo:
            done.append(run_job(j))
            print(f"  {done[-1]['name']}: {done[-1]['seconds']:.0f} s", flush=True)
    results = {d["name"]: d for d in done}
    text = report(results, args, reference)
    print(text)
    (args.out / "tables.md").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                       "reference": reference, "results": results}, indent=1))
    plots(results, args)
    print(f"total {time.perf_counter() - t0:.0f} s; plots: {args.out / 'learch.png'}")


if __name__ == "__main__":
    main()
