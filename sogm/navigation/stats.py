"""Statistics over navigation episodes: means with bootstrap intervals, paired ratios, summaries and tables.

Collisions come in a few long contacts, so a mean over ~50 episodes is uncertain by a large factor: the tables
carry bootstrap intervals, and predictors are compared on the episodes both ran (same seed and crowd), resampled
in pairs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sogm.core.errors import SogmError
from sogm.navigation.config import CROWD_LEVELS
from sogm.navigation.episode import EpisodeResult


def bootstrap_mean_ci(values, level: float = 0.95, n: int = 4000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean over episodes: collisions come in a few long contacts, so
    their mean over ~50 episodes is uncertain by a large factor, and a table without the interval misleads."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return float("nan"), float("nan")
    means = v[np.random.default_rng(seed).integers(0, len(v), (n, len(v)))].mean(1)
    return float(np.quantile(means, (1 - level) / 2)), float(np.quantile(means, (1 + level) / 2))


def paired_ratio(a: list[EpisodeResult], b: list[EpisodeResult], key: str, level: float = 0.95, n: int = 4000,
                 seed: int = 0) -> tuple[float, float, float]:
    """mean(a.key) / mean(b.key) over the episodes both ran (same seed and crowd) and its bootstrap interval,
    resampling episodes in pairs (the same worlds for both predictors). NaN where b's mean is 0."""
    bk = {(r.seed, r.crowd): getattr(r, key) for r in b}
    pairs = np.array([(getattr(r, key), bk[(r.seed, r.crowd)]) for r in a if (r.seed, r.crowd) in bk], float)
    return _ratio_of_sums(pairs, level, n, seed)


def _ratio_of_sums(pairs: np.ndarray, level: float, n: int, seed: int) -> tuple[float, float, float]:
    """sum(a) / sum(b) of (E, 2) pairs (a, b) and its bootstrap interval over the pairs; NaN where sum(b) is 0."""
    if len(pairs) == 0 or pairs[:, 1].sum() == 0:
        return float("nan"), float("nan"), float("nan")
    pick = pairs[np.random.default_rng(seed).integers(0, len(pairs), (n, len(pairs)))]  # (n, E, 2)
    num, den = pick[..., 0].sum(1), pick[..., 1].sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(den > 0, num / den, np.where(num > 0, np.inf, np.nan))  # inf: b is 0 in that resample
    ratios = ratios[~np.isnan(ratios)]
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2], method="nearest")
    return float(pairs[:, 0].sum() / pairs[:, 1].sum()), float(lo), float(hi)


def paired_time_ratio(a: list[EpisodeResult], b: list[EpisodeResult], level: float = 0.95, n: int = 4000,
                      seed: int = 0) -> tuple[float, float, float, int]:
    """Time to finish of a over b's on the episodes both reached the goal in, its bootstrap interval over those
    episodes, and how many they are: each predictor's own mean covers the episodes it finished, and one that
    gives up on the hard ones looks fast."""
    bk = {(r.seed, r.crowd): r.time_to_finish for r in b if r.success}
    both = np.array([(r.time_to_finish, bk[(r.seed, r.crowd)]) for r in a if r.success and (r.seed, r.crowd) in bk],
                    float).reshape(-1, 2)
    return (*_ratio_of_sums(both, level, n, seed), len(both))


def summarise(results: list[EpisodeResult]) -> dict:
    if not results:
        return {}
    ok = [r for r in results if r.success]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else float("nan")  # noqa: E731
    return {"episodes": len(results), "success_rate": 100.0 * len(ok) / len(results),
            "collision_ratio": mean([r.collision_ratio for r in results]),
            "collision_ratio_ci95": bootstrap_mean_ci([r.collision_ratio for r in results]),
            "risk_ratio": mean([r.risk_ratio for r in results]),
            "time_to_finish": mean([r.time_to_finish for r in ok]),
            "stopped_ratio": mean([r.stopped_ratio for r in results]),
            "static_contact_ratio": mean([r.static_contact_ratio for r in results]),
            "plan_ms": mean([r.plan_ms for r in results]), "network_ms": mean([r.network_ms for r in results]),
            **contact_summary(results), **localisation_summary(results)}


def localisation_summary(results: list[EpisodeResult]) -> dict:
    """What the robot knew (the episodes' map and pose sources, joined where they differ) and, over the episodes,
    the mean and the largest of its pose error (m, deg) and the mean and largest CPU time of localisation per
    sweep (ms)."""
    join = lambda key: "/".join(sorted({getattr(r, key) for r in results}))  # noqa: E731
    return {"map_source": join("map_source"), "pose_source": join("pose_source"),
            "position_error_mean": float(np.mean([r.position_error_mean for r in results])),
            "position_error_max": float(max(r.position_error_max for r in results)),
            "yaw_error_mean": float(np.mean([r.yaw_error_mean for r in results])),
            "yaw_error_max": float(max(r.yaw_error_max for r in results)),
            "localisation_ms": float(np.mean([r.localisation_ms for r in results])),
            "localisation_ms_max": float(max(r.localisation_ms_max for r in results))}


def contact_summary(results: list[EpisodeResult]) -> dict:
    """How many contacts, the % that came from behind the robot (approach > 90 deg) and the mean speed of the
    people who made them."""
    events = [e for r in results for e in r.contacts]
    if not events:
        return {"contacts": 0, "contacts_from_behind": float("nan"), "contact_person_speed": float("nan")}
    behind = [e["approach_deg"] > 90 for e in events]
    return {"contacts": len(events), "contacts_from_behind": 100.0 * float(np.mean(behind)),
            "contact_person_speed": float(np.mean([e["person_speed"] for e in events]))}


def table(summaries: dict[str, dict]) -> str:
    head = ("| predictor | episodes | success % | collision ratio % (95 % interval) | risk ratio % | time to finish s "
            "| time stopped % | wall contact % | contacts (% from behind) | replan ms (of it the network) "
            "| map, pose | pose error m, deg (max) | localisation CPU ms a sweep (max) |")
    lines = [head, "|" + "---|" * 13]
    for name, s in summaries.items():
        lo, hi = s.get("collision_ratio_ci95", (float("nan"),) * 2)
        lines.append(f"| {name} | {s['episodes']} | {s['success_rate']:.1f} | {s['collision_ratio']:.2f} "
                     f"({lo:.2f}-{hi:.2f}) | {s['risk_ratio']:.2f} | {s['time_to_finish']:.2f} | "
                     f"{s['stopped_ratio']:.1f} | {s['static_contact_ratio']:.2f} | {s.get('contacts', 0)} "
                     f"({s.get('contacts_from_behind', float('nan')):.0f}) | {s['plan_ms']:.0f} "
                     f"({s.get('network_ms', 0.0):.0f}) "
                     f"| {s.get('map_source', 'true')}, {s.get('pose_source', 'true')} "
                     f"| {s.get('position_error_mean', 0.0):.3f}, {s.get('yaw_error_mean', 0.0):.2f} "
                     f"({s.get('position_error_max', 0.0):.2f}, {s.get('yaw_error_max', 0.0):.1f}) "
                     f"| {s.get('localisation_ms', 0.0):.1f} ({s.get('localisation_ms_max', 0.0):.0f}) |")
    return "\n".join(lines)



def common_episodes(rows: dict[str, list[EpisodeResult]]) -> dict[str, list[EpisodeResult]]:
    """Each row cut to the episodes (seed, crowd) that every row ran, so that rows compare like with like."""
    common = set.intersection(*({(r.seed, r.crowd) for r in rs} for rs in rows.values()))
    if not common:
        raise SogmError("the rows share no episode (same seed and crowd)")
    return {k: [r for r in rs if (r.seed, r.crowd) in common] for k, rs in rows.items()}


REPLICATE = 10**7  # seed offset per replicate: pairing keys on (seed, crowd), and episode seeds stay below it


def pooled(folders: list[list[EpisodeResult]]) -> list[EpisodeResult]:
    """The episodes of several folders as one row: ranges of other seeds are simply joined; where a folder repeats
    episodes already there (a replicate: the same episodes by a policy of another training seed), the k-th
    folder's seeds are offset by k * REPLICATE, so that it pairs with the k-th replicate of another row."""
    seen, out = set(), []
    for k, episodes in enumerate(folders):
        if {(r.seed, r.crowd) for r in episodes} & seen:
            episodes = [replace(r, seed=r.seed + k * REPLICATE) for r in episodes]
        seen |= {(r.seed, r.crowd) for r in episodes}
        out += episodes
    return out


def compare_table(rows: dict[str, list[EpisodeResult]], against: list[str]) -> str:
    """A markdown table of the episodes every row ran, with collisions paired against each row in `against`."""
    rows = common_episodes(rows)
    n = len(next(iter(rows.values())))
    head = (f"| {n} common episodes | success % | collision ratio % | episodes with a contact | "
            + " | ".join(f"collisions / {a}" for a in against)
            + f" | time to finish s | time / {against[0]} (episodes both reached) | risk ratio % | "
            "contacts (% from behind) |")
    lines = [head, "|" + "---|" * (8 + len(against))]
    for name, rs in rows.items():
        s = summarise(rs)
        ratios = [("" if a == name else "%.2fx (%.2f-%.2f)" % paired_ratio(rs, rows[a], "collision_ratio"))
                  for a in against]
        lines.append(f"| {name} | {s['success_rate']:.1f} | {s['collision_ratio']:.2f} | "
                     f"{sum(r.collision_ratio > 0 for r in rs)} | " + " | ".join(ratios)
                     + f" | {s['time_to_finish']:.2f} | "
                     + ("" if name == against[0] else
                        "%.2fx (%.2f-%.2f, %d)" % paired_time_ratio(rs, rows[against[0]]))
                     + f" | {s['risk_ratio']:.2f} | {s['contacts']} "
                     f"({s['contacts_from_behind']:.0f}) |")
    return "\n".join(lines)


def crowd_table(rows: dict[str, list[EpisodeResult]]) -> str:
    """Success, collision ratio and time stopped per crowd level, on the episodes every row ran: where a
    predictor gains or loses is usually one crowd level, which the pooled row hides."""
    rows = common_episodes(rows)
    crowds = sorted({r.crowd for rs in rows.values() for r in rs},
                    key=lambda c: CROWD_LEVELS.index(c) if c in CROWD_LEVELS else len(CROWD_LEVELS))
    counts = {c: sum(r.crowd == c for r in next(iter(rows.values()))) for c in crowds}
    head = "| success % / collision ratio % / time stopped % | " + " | ".join(
        f"{c} ({counts[c]})" for c in crowds) + " |"
    lines = [head, "|" + "---|" * (1 + len(crowds))]
    for name, rs in rows.items():
        cells = []
        for c in crowds:
            s = summarise([r for r in rs if r.crowd == c])
            cells.append(f"{s['success_rate']:.0f} / {s['collision_ratio']:.2f} / {s['stopped_ratio']:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
