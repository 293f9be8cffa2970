"""The navigator's tracker (sogm.tracking.perception.Tracker) against simulator truth: how far each tracked point's
velocity is from the true velocity of the person it belongs to, with the shipped settings, without splitting
merged clusters (split_merged) and without the cap on centroid jumps (max_speed), side by side on the same sweeps.

    .venv/bin/python benchmarks/tracker.py [LOG:SESSION ...] [--worlds SEED:CROWD ...]
                                            # default: six simulated worlds, 120 sweeps each

Reads simulated sessions (gt/ labels, poses, instances and agents): the points labelled dynamic are tracked
frame by frame, as `sogm.labels.tracks` does for training. The first second of each session is skipped
(tracks are young). Per session and setting: the share of points whose track reads > 2.4 m/s (no simulated
person walks faster than 1.55 m/s), the error |v - v_true| (median, mean, mean over walkers > 0.5 m/s) and the
share of the walkers' points whose cluster holds more than one person.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace

import numpy as np

from sogm.core.classes import Label
from sogm.data.log import Log, stamp_name
from sogm.tracking.perception import PerceptionConfig, Tracker, track_clusters

SKIP_FRAMES = 10
DEFAULT_WORLDS = ((13, "HIGH"), (14, "LOW"), (15, "MEDIUM"), (16, "HIGH"), (17, "MEDIUM"), (18, "HIGH"))


def velocity_errors(log_dir: str, session_id: str, cfg: PerceptionConfig) -> dict:
    session = Log(log_dir).session(session_id)
    poses, stamps = session.gt_poses(), session.stamps
    with np.load(session.root / "gt" / "agents.npz") as agents:
        t_agents, v_agents = agents["t"], agents["vel"]
    tracker = Tracker(cfg)
    speeds, errors, walking, merged = [], [], [], []
    for i in range(len(stamps)):
        keep = session.gt_labels(i) == Label.DYNAMIC
        person = np.load(session.root / "gt" / "instances" / f"{stamp_name(stamps[i])}.npy")[keep]
        p = session.read_frame(i).points[keep].astype(np.float64) @ poses[i][:3, :3].T + poses[i][:3, 3]
        labels, _, tracks = track_clusters(p[:, :2], tracker, stamps[i] - stamps[i - 1] if i else 0.1)
        if i < SKIP_FRAMES or not len(labels):
            continue
        v = tracker.velocities(tracks)[labels]
        v_true = v_agents[int(np.argmin(np.abs(t_agents - stamps[i])))][person]
        speeds.append(np.hypot(*v.T))
        errors.append(np.hypot(*(v - v_true).T))
        walking.append(np.hypot(*v_true.T) > 0.5)
        people = np.array([len(np.unique(person[labels == k])) for k in range(labels.max() + 1)])
        merged.append(people[labels] > 1)
    speeds, errors, walking, merged = map(np.concatenate, (speeds, errors, walking, merged))
    return {"fast": float(np.mean(speeds > 2.4)), "median": float(np.median(errors)),
            "mean": float(np.mean(errors)), "walkers": float(np.mean(errors[walking])),
            "merged": float(np.mean(merged[walking]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sessions", nargs="*", metavar="LOG:SESSION")
    ap.add_argument("--worlds", nargs="+", metavar="SEED:CROWD", help="the worlds to simulate when no session is "
                    "given (default: " + " ".join(f"{s}:{c}" for s, c in DEFAULT_WORLDS) + ")")
    args = ap.parse_args()
    worlds = [(int(w.split(":")[0]), w.split(":")[1]) for w in args.worlds] if args.worlds else DEFAULT_WORLDS
    with tempfile.TemporaryDirectory(prefix="sogm_tracker_") as tmp:
        if not args.sessions:
            from sogm.simulator import simulate

            for seed, crowd in worlds:
                log = simulate(f"{tmp}/{seed}", sessions=2, frames=120, seed=seed, crowd=crowd, progress=False)
                args.sessions.append(f"{log.root}:s01_run")
        shipped = PerceptionConfig()
        settings = {"shipped": shipped,
                    "no split by size": replace(shipped, max_person_reach=np.inf),
                    "no splitting": replace(shipped, split_claim=0.0, max_person_reach=np.inf),
                    "no splitting, no jump cap": replace(shipped, split_claim=0.0, max_person_reach=np.inf,
                                                         max_speed=np.inf)}
        print("session | setting | > 2.4 m/s % | |v - v_true| median / mean / walkers m/s | walkers' points in "
              "clusters of several people %")
        walkers = {name: [] for name in settings}
        for spec in args.sessions:
            log_dir, _, session_id = spec.rpartition(":")
            for name, cfg in settings.items():
                r = velocity_errors(log_dir, session_id, cfg)
                walkers[name].append(r["walkers"])
                print(f"{spec} | {name} | {100 * r['fast']:.1f} | {r['median']:.2f} / {r['mean']:.2f} / "
                      f"{r['walkers']:.2f} | {100 * r['merged']:.0f}")
        for name, errors in walkers.items():
            print(f"all {len(args.sessions)} sessions | {name} | mean error on walkers {np.mean(errors):.3f} m/s "
                  f"({np.mean(errors) / np.mean(walkers['no splitting']):.2f}x no splitting)")


if __name__ == "__main__":
    main()
