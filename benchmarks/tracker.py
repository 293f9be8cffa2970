"""The navigator's tracker (sogm.plan.perception.Tracker) against simulator truth: how far each tracked point's
velocity is from the true velocity of the person it belongs to, with the shipped settings and without the cap
on centroid jumps (max_speed), side by side on the same sweeps.

    .venv/bin/python benchmarks/tracker.py [LOG:SESSION ...]   # default: one simulated HIGH-crowd session

Reads simulated sessions (gt/ labels, poses, instances and agents): the points labelled dynamic are tracked
frame by frame, as `sogm.datasets.tracks` does for training. The first second of each session is skipped
(tracks are young). Per session and setting: the share of points whose track reads > 2.4 m/s (no simulated
person walks faster than 1.55 m/s) and the error |v - v_true| (median, mean, mean over walkers > 0.5 m/s).
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace

import numpy as np

from sogm.datasets.log import Log, stamp_name
from sogm.datasets.tracks import SweepTracker
from sogm.labels import Label
from sogm.plan.perception import PerceptionConfig

SKIP_FRAMES = 10


def velocity_errors(log_dir: str, session_id: str, cfg: PerceptionConfig) -> dict:
    session = Log(log_dir).session(session_id)
    poses, stamps = session.gt_poses(), session.stamps
    with np.load(session.root / "gt" / "agents.npz") as agents:
        t_agents, v_agents = agents["t"], agents["vel"]
    tracker = SweepTracker(cfg)
    speeds, errors, walking = [], [], []
    for i in range(len(stamps)):
        keep = session.gt_labels(i) == Label.DYNAMIC
        person = np.load(session.root / "gt" / "instances" / f"{stamp_name(stamps[i])}.npy")[keep]
        p = session.read_frame(i).points[keep].astype(np.float64) @ poses[i][:3, :3].T + poses[i][:3, 3]
        v = tracker.update(p[:, :2], stamps[i] - stamps[i - 1] if i else 0.1)
        if i < SKIP_FRAMES or not len(v):
            continue
        v_true = v_agents[int(np.argmin(np.abs(t_agents - stamps[i])))][person]
        speeds.append(np.hypot(*v.T))
        errors.append(np.hypot(*(v - v_true).T))
        walking.append(np.hypot(*v_true.T) > 0.5)
    speeds, errors, walking = map(np.concatenate, (speeds, errors, walking))
    return {"fast": float(np.mean(speeds > 2.4)), "median": float(np.median(errors)),
            "mean": float(np.mean(errors)), "walkers": float(np.mean(errors[walking]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sessions", nargs="*", metavar="LOG:SESSION")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sogm_tracker_") as tmp:
        if not args.sessions:
            from sogm.datasets.simulator import simulate

            log = simulate(tmp, sessions=2, frames=80, seed=13, crowd="HIGH")
            args.sessions = [f"{log.root}:s01_run"]
        settings = {"shipped": PerceptionConfig(), "no jump cap": replace(PerceptionConfig(), max_speed=np.inf)}
        print("session | setting | > 2.4 m/s % | |v - v_true| median / mean / walkers m/s")
        for spec in args.sessions:
            log_dir, _, session_id = spec.rpartition(":")
            for name, cfg in settings.items():
                r = velocity_errors(log_dir, session_id, cfg)
                print(f"{spec} | {name} | {100 * r['fast']:.1f} | {r['median']:.2f} / {r['mean']:.2f} / "
                      f"{r['walkers']:.2f}")


if __name__ == "__main__":
    main()
