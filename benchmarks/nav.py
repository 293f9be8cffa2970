"""Closed-loop navigation benchmark: every predictor on the same episodes (seeds x crowd levels).

    .venv/bin/python benchmarks/nav.py --out runs/bench_nav [--episodes 51] [--predictors nopreds linsogm gtsogm]
                                       [--run RUN for deepsogm, deeplinsogm] [--workers 2] [--quick]
                                       [--replan-period 0.2]

Episodes are resumable (one json each under OUT/<predictor>/), so predictors can run in separate processes
into one OUT and a last call with all of them prints the table. Prints the table, the ratios the issue's
target asks for (DeepSOGM, DeepLinSOGM, LinSOGM and GtLinSOGM, each vs NoPreds and GtSOGM), and writes
table.md, summary.json and metrics.png into OUT.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("runs/bench_nav"))
    ap.add_argument("--episodes", type=int, default=51, help="per predictor; crowd levels LOW/MEDIUM/HIGH cycle")
    ap.add_argument("--predictors", nargs="+", default=["nopreds", "linsogm", "gtsogm"])
    ap.add_argument("--run", help="trained run directory, needed for deepsogm and deeplinsogm")
    ap.add_argument("--seed", type=int, default=100, help="first seed (tests use low seeds)")
    ap.add_argument("--workers", type=int, default=1, help="episodes run at once, in separate processes")
    ap.add_argument("--quick", action="store_true", help="3 short episodes per predictor (a smoke test)")
    ap.add_argument("--network-present-only", action="store_true",
                    help="deepsogm: t = 0 from the network alone, without the perceived points")
    ap.add_argument("--replan-period", type=float, default=None, help="s between replans (NavConfig's default)")
    ap.add_argument("--track-at-replans", action="store_true",
                    help="the tracker reads only the sweeps the replans read (NavConfig.track_every_sweep off)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    from sogm.core.io import write_json, write_text
    from sogm.navigation.config import NavConfig
    from sogm.navigation.runner import episode_plan, plot, run_many
    from sogm.navigation.stats import paired_ratio, summarise, table

    cfg = NavConfig(time_limit=4.0 if args.quick else NavConfig.time_limit,
                    replan_period=args.replan_period or NavConfig.replan_period,
                    observed_present=not args.network_present_only, track_every_sweep=not args.track_at_replans)
    n = 3 if args.quick else args.episodes
    out = args.out / ("quick" if args.quick else "")
    plan = episode_plan(n, args.seed)
    results = {p: run_many(p, plan, cfg, out, args.run, workers=args.workers) for p in args.predictors}
    summaries = {p: summarise(r) for p, r in results.items()}
    text = table(summaries)
    write_text(out / "table.md", text + "\n")
    write_json(out / "summary.json", summaries)
    plot(results, out / "metrics.png")
    print(f"{n} episodes per predictor, seeds {args.seed}..{args.seed + n - 1}, crowds LOW/MEDIUM/HIGH; "
          f"replan every {cfg.replan_period} s; load {os.getloadavg()[0]:.1f}")
    print(text)
    candidates = ("deepsogm", "deeplinsogm", "linsogm", "gtlinsogm")
    for cand in [p for p in candidates if p in summaries and "nopreds" in summaries]:
        # ratios over the same episodes, with paired bootstrap intervals (episodes resampled in pairs)
        fmt = lambda r: f"{r[0]:.2f} (95 % interval {r[1]:.2f}-{r[2]:.2f})"  # noqa: E731
        c, no = summaries[cand], summaries["nopreds"]
        print(f"{cand} / nopreds: collision {fmt(paired_ratio(results[cand], results['nopreds'], 'collision_ratio'))} "
              f"(target <= 0.5), risk {fmt(paired_ratio(results[cand], results['nopreds'], 'risk_ratio'))}, "
              f"time to finish {c['time_to_finish'] / no['time_to_finish']:.2f} (target <= 1.10)")
        if "gtsogm" in summaries:
            print(f"{cand} / gtsogm: collision {fmt(paired_ratio(results[cand], results['gtsogm'], 'collision_ratio'))}"
                  f" (target <= 1.25), risk {fmt(paired_ratio(results[cand], results['gtsogm'], 'risk_ratio'))}")
    print(f"wrote {out / 'table.md'}, summary.json, metrics.png")


if __name__ == "__main__":
    main()
