"""Where a predictor's collisions come from: how long before each contact its forecast held the person there.

    .venv/bin/python benchmarks/nav_contacts.py EPISODES_DIR --predictor deeplinsogm --run RUN --out OUT
                                                [--workers 2] [--replan-period 0.2]

EPISODES_DIR is a predictor folder of benchmarks/nav.py (one json per episode). Every episode there with a
contact is run again with its trace (episodes are seeded; each must reproduce its recorded collision ratio,
under the default NavConfig that benchmarks/nav.py uses but for the replan period). For each contact onset
(the robot disc first overlaps a person) and lead L, the replan made at least L s before the onset is read: the
contact was foreseen L s ahead when that replan's dynamic costmap is LETHAL (forecast occupancy >=
lethal_probability) anywhere on the person's body (their disc grown by a cell: a lidar sees only a person's
near side). The trace keeps every 5th SOGM layer (0.5 s apart), so the layer read is the one nearest the
onset, against where the person really was at that layer's time. Also: whether the person was perceived at
that replan (LETHAL at their position in layer 0). A contact foreseen 1.5 s ahead that still happened is the
planner's or the robot's dynamics'; one never foreseen although perceived is the forecast's; one not even
perceived is occlusion or field of view.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

LEADS = (0.5, 1.0, 1.5, 2.0)  # s before the onset


def contact_onsets(tr: dict, robot_radius: float) -> list[tuple[int, int]]:
    """(step, person) of every onset of an overlap between the robot disc and a person in a trace."""
    gap = (np.hypot(*(tr["people_xy"] - tr["robot_xy"][:, None]).transpose(2, 0, 1))
           - tr["people_radius"][None] - robot_radius)
    touching = gap < 0
    before = np.vstack([np.zeros((1, touching.shape[1]), bool), touching[:-1]])
    return [(int(k), int(a)) for k, a in np.argwhere(touching & ~before)]


def lethal_at(tr: dict, replan: int, xy: np.ndarray, radius: float, layer: int, grid) -> bool | None:
    """Whether stored layer `layer` of the replan's dynamic costmap is LETHAL within radius + one cell of world
    `xy` (None: the point is off the grid or the layer past the stored ones)."""
    from sogm.costmap.nav2 import LETHAL, disc_footprint
    from sogm.tracking.perception import robot_xy_to_cells, world_to_robot

    cost = tr["dynamic_cost"][replan]
    if layer >= len(cost):
        return None
    r, c, inside = robot_xy_to_cells(world_to_robot(xy[None], tr["replan_pose"][replan]), grid)
    if not inside[0]:
        return None
    disc = disc_footprint(radius + grid.dl, grid.dl)
    rr, cc = (np.argwhere(disc) - disc.shape[0] // 2 + [r[0], c[0]]).T
    ok = (rr >= 0) & (rr < cost.shape[1]) & (cc >= 0) & (cc < cost.shape[2])
    return bool((cost[layer, rr[ok], cc[ok]] == LETHAL).any())


def diagnose(tr: dict, robot_radius: float, grid) -> list[dict]:
    """One record per contact onset of a trace: time, person, and foreseen / perceived per lead."""
    out = []
    t, replan_t = tr["t"], tr["replan_t"]
    layer_dt = float(tr["dt"] * tr["layer_stride"])

    def step(time: float) -> int:  # the trace step nearest a time
        return int(np.argmin(np.abs(t - time)))

    for k, a in contact_onsets(tr, robot_radius):
        rec = {"t": float(t[k]), "person": a, "foreseen": {}, "perceived": {}}
        for lead in LEADS:
            earlier = np.flatnonzero(replan_t <= t[k] - lead + 1e-6)
            if not len(earlier):
                continue
            j = int(earlier[-1])
            layer = int(round((t[k] - replan_t[j]) / layer_dt))
            there = tr["people_xy"][step(replan_t[j] + layer * layer_dt), a]
            radius = float(tr["people_radius"][a])
            rec["foreseen"][lead] = lethal_at(tr, j, there, radius, layer, grid)
            rec["perceived"][lead] = lethal_at(tr, j, tr["people_xy"][step(replan_t[j]), a], radius, 0, grid)
        out.append(rec)
    return out


def summary_table(records: list[dict]) -> str:
    n = len(records)
    lines = ["| lead (s before the onset) | foreseen | perceived, not foreseen | not perceived |",
             "|---|---|---|---|"]
    for lead in LEADS:
        have = [r for r in records if lead in r["foreseen"]]
        fore = sum(bool(r["foreseen"][lead]) for r in have)
        seen = sum(bool(r["perceived"][lead]) and not r["foreseen"][lead] for r in have)
        lines.append(f"| {lead:.1f} | {fore} | {seen} | {len(have) - fore - seen} |")
    return f"{n} contacts\n\n" + "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("episodes", type=Path, help="a predictor folder of benchmarks/nav.py")
    ap.add_argument("--predictor", required=True)
    ap.add_argument("--run", help="trained run directory, for deepsogm and deeplinsogm")
    ap.add_argument("--out", type=Path, required=True, help="where the re-run episodes and their traces go")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--replan-period", type=float, default=None, help="s between replans (NavConfig's default)")
    args = ap.parse_args()
    from sogm.core.errors import SogmError
    from sogm.core.grid import GridConfig
    from sogm.core.io import write_text
    from sogm.navigation.config import NavConfig
    from sogm.navigation.runner import read_episodes, run_many
    from sogm.simulator.robot import ROBOT_RADIUS
    from sogm.viz.nav_view import load_trace

    try:
        recorded = [r for r in read_episodes(args.episodes) if r.contacts]
    except SogmError as e:
        raise SystemExit(f"nav_contacts: {e}") from None
    if not recorded:
        raise SystemExit(f"nav_contacts: no episode with a contact in {args.episodes}")
    plan = [(r.seed, r.crowd) for r in recorded]
    try:
        cfg = NavConfig(replan_period=args.replan_period or NavConfig.replan_period)
        rerun = run_many(args.predictor, plan, cfg, args.out, args.run, traces=True, workers=args.workers)
    except SogmError as e:
        raise SystemExit(f"nav_contacts: {e}") from None
    records, lines = [], []
    for old, new in zip(recorded, rerun):
        name = f"{new.seed:04d}_{new.crowd}"
        if abs(old.collision_ratio - new.collision_ratio) > 1e-9:
            raise SystemExit(f"nav_contacts: episode {name} did not reproduce (collision ratio "
                             f"{old.collision_ratio:.3f} recorded, {new.collision_ratio:.3f} now): other settings?")
        for rec in diagnose(load_trace(args.out / args.predictor / f"{name}.trace.npz"), ROBOT_RADIUS,
                            GridConfig()):
            records.append(rec)
            marks = ["F" if rec["foreseen"].get(lead) else "p" if rec["perceived"].get(lead) else "-"
                     for lead in LEADS]
            cells = " ".join(f"{lead:.1f}s:{m}" for lead, m in zip(LEADS, marks))
            lines.append(f"{name} t={rec['t']:.1f} person {rec['person']}: {cells}")
    text = summary_table(records)
    text += "\n\nper contact (F foreseen, p perceived but not foreseen, - neither):\n" + "\n".join(lines)
    print(text)
    write_text(args.out / "contacts.md", text + "\n")


if __name__ == "__main__":
    main()
