"""Paired navigation table over episode folders of separate runs (other networks, seed ranges, machines).

    .venv/bin/python benchmarks/nav_compare.py NAME=DIR[,DIR...] ... [--against NAME ...] [--out table.md]

Each DIR is a predictor folder written by benchmarks/nav.py or `sogm nav` (OUT/<predictor>/, one json per
episode); several DIRs under one NAME are pooled: ranges of other seeds (e.g. from seeds 100 and 151), or
replicates of the same episodes (e.g. policies of two PPO seeds), where the k-th DIR of a NAME is paired with the
k-th DIR of every other NAME (so give every NAME its replicates in the same order). Only the episodes that every
NAME ran (same seed and crowd, and replicate) enter the table, so its rows compare like with like. Per row:
success, collision ratio, the paired ratio of collisions against each `--against` name (default: the first
NAME) with its bootstrap 95 % interval, time to finish, its ratio to the first `--against` name's on the
episodes both reached the goal in, risk ratio and the contacts (% from behind the robot); then success,
collision ratio and time stopped per crowd level.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rows", nargs="+", metavar="NAME=DIR[,DIR...]")
    ap.add_argument("--against", nargs="*", default=None, help="names to pair every row against")
    ap.add_argument("--out", type=Path, help="also write the table (markdown) here")
    args = ap.parse_args()
    from sogm.core.errors import SogmError
    from sogm.core.io import write_text
    from sogm.navigation.runner import read_episodes
    from sogm.navigation.stats import compare_table, crowd_table, pooled

    rows = {}
    for spec in args.rows:
        name, sep, dirs = spec.partition("=")
        if not sep or not name or not dirs:
            raise SystemExit(f"nav_compare: {spec!r} is not NAME=DIR[,DIR...]")
        try:
            rows[name] = pooled([read_episodes(Path(d)) for d in dirs.split(",")])
        except SogmError as e:
            raise SystemExit(f"nav_compare: {e}") from None
    against = args.against if args.against is not None else [next(iter(rows))]
    unknown = [a for a in against if a not in rows]
    if unknown:
        raise SystemExit(f"nav_compare: --against {', '.join(unknown)}: not a row (have {', '.join(rows)})")
    text = compare_table(rows, against) + "\n\nPer crowd level (episodes):\n\n" + crowd_table(rows)
    print(text)
    if args.out:
        write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
