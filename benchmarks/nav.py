"""Closed-loop navigation benchmark: every predictor on the same episodes (seeds x crowd levels).

    .venv/bin/python benchmarks/nav.py --out runs/bench_nav [--episodes 51] [--predictors nopreds linsogm gtsogm]
                                       [--run RUN for deepsogm, deeplinsogm] [--workers 2] [--quick]
                                       [--replan-period 0.2] [--knowledge own|exact|both] [--mapping-frames 400]

Episodes are resumable (one json each under OUT/<predictor>/), so predictors can run in separate processes
into one OUT and a last call with all of them prints the table. Prints the table, the ratios the issue's
target asks for (DeepSOGM, DeepLinSOGM, LinSOGM and GtLinSOGM, each vs NoPreds and GtSOGM), and writes
table.md, summary.json and metrics.png into OUT.

--knowledge: what the robot knows (NavConfig.map_source, pose_source). "own", the default: its map from the
annotation of a mapping session and its pose from its lidar. "exact": the simulator's map and pose. "both" runs
the same episodes both ways, into OUT/own/ and OUT/exact/ (the prior maps shared in OUT/maps/), and adds a table
of the two side by side: success, collisions (and their ratio, paired over the episodes), the pose error, the
localisation's ms per sweep, and the mapping session's one-off simulation and annotation time per world.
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
    ap.add_argument("--knowledge", choices=("own", "exact", "both"), default="own",
                    help="the robot's own map and pose (annotation, lidar), the simulator's (exact), or both")
    ap.add_argument("--mapping-frames", type=int, default=None, help="sweeps of the mapping session (NavConfig's)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    from dataclasses import replace

    from sogm.navigation.config import NavConfig

    cfg = NavConfig(time_limit=4.0 if args.quick else NavConfig.time_limit,
                    replan_period=args.replan_period or NavConfig.replan_period,
                    observed_present=not args.network_present_only, track_every_sweep=not args.track_at_replans,
                    mapping_frames=args.mapping_frames or NavConfig.mapping_frames)
    own = replace(cfg, map_source="annotation", pose_source="lidar")
    exact = replace(cfg, map_source="true", pose_source="true")
    n = 3 if args.quick else args.episodes
    out = args.out / ("quick" if args.quick else "")
    if args.knowledge != "both":
        compare(args, own if args.knowledge == "own" else exact, n, out)
        return
    results = {name: compare(args, c, n, out / name, map_cache=out / "maps") for name, c in (("own", own),
                                                                                          ("exact", exact))}
    knowledge_table(results, out)


def compare(args, cfg, n: int, out: Path, map_cache: Path | None = None) -> dict:
    """Every predictor on the same n episodes with `cfg`, the table and the ratios printed; -> their results."""
    from sogm.core.io import write_json, write_text
    from sogm.navigation.runner import episode_plan, plot, run_many
    from sogm.navigation.stats import paired_ratio, summarise, table

    plan = episode_plan(n, args.seed)
    results = {p: run_many(p, plan, cfg, out, args.run, workers=args.workers, map_cache=map_cache)
               for p in args.predictors}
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
    return results


def knowledge_table(results: dict, out: Path) -> None:
    """The robot's own map and pose against the simulator's, per predictor, on the same episodes."""
    import json

    import numpy as np

    from sogm.core.io import write_text
    from sogm.navigation.stats import paired_time_ratio, summarise

    lines = ["| predictor | map, pose | episodes | success % | collision ratio % (95 % interval) | episodes with a "
             "contact | time to finish s | time / exact (episodes both reached) | pose error mean m, deg "
             "| pose error max m, deg | localisation CPU ms a sweep (max) |", "|" + "---|" * 11]
    for p in results["own"]:
        for name in ("own", "exact"):
            rs, s = results[name][p], summarise(results[name][p])
            ratio = "" if name == "exact" else "%.2fx (%.2f-%.2f, %d)" % paired_time_ratio(rs, results["exact"][p])
            lo, hi = s["collision_ratio_ci95"]
            lines.append(f"| {p} | {s['map_source']}, {s['pose_source']} | {s['episodes']} | {s['success_rate']:.1f} "
                         f"| {s['collision_ratio']:.2f} ({lo:.2f}-{hi:.2f}) | {sum(r.collision_ratio > 0 for r in rs)} "
                         f"| {s['time_to_finish']:.2f} | {ratio} "
                         f"| {s['position_error_mean']:.3f}, {s['yaw_error_mean']:.2f} "
                         f"| {s['position_error_max']:.3f}, {s['yaw_error_max']:.2f} "
                         f"| {s['localisation_ms']:.1f} ({s['localisation_ms_max']:.0f}) |")
    metas = []
    for f in sorted((out / "maps").glob("*.npz")):
        with np.load(f) as d:
            metas.append(json.loads(str(d["meta"])))
    if metas:
        def seconds(key):  # mean (max) over the worlds
            v = [m[key] for m in metas if key in m]
            return f"{np.mean(v):.1f} ({max(v):.1f})" if v else "-"

        lines += ["", f"mapping session, per world ({len(metas)} worlds, {metas[0]['frames']} sweeps each), s mean "
                  f"(max): simulate {seconds('simulate_s')} wall, {seconds('simulate_cpu_s')} CPU; annotate "
                  f"{seconds('annotate_s')} wall, {seconds('annotate_cpu_s')} CPU; load {os.getloadavg()[0]:.1f}"]
    text = "\n".join(lines)
    write_text(out / "knowledge.md", text + "\n")
    print(text)


if __name__ == "__main__":
    main()
