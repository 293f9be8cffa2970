"""`simulate`: record a multi-session log with exact ground truth under sessions/<id>/gt/."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import save_npy, save_npz
from sogm.data.log import Log, Session, stamp_name
from sogm.simulator.crowd import crowd_density
from sogm.simulator.lidar import get_preset
from sogm.simulator.robot import ROBOT_RADIUS
from sogm.simulator.simulation import Simulation

FUTURE_HORIZON = 4.0  # s of pedestrian tracks recorded past the last frame (for SOGM futures)
# Bumped whenever the same arguments would give different files: an older session is then re-simulated.
SIM_VERSION = 5


def session_id(index: int) -> str:
    return f"s{index:02d}_{'map' if index == 0 else 'run'}"


def simulate(out: str | Path, sessions: int = 3, frames: int = 100, seed: int = 0, preset: str = "vlp32",
             crowd: str = "MEDIUM", progress: bool = True, with_poses: bool = False,
             layout: str | None = None, inattentive: float = 0.0, gt: bool = True) -> Log:
    """Simulate `sessions` sessions of `frames` sweeps each into the log at `out`; returns the Log.

    Session 0 is the mapping session (few or no people), the rest are runs. Same arguments give
    byte-identical files. Finished sessions (same arguments) are skipped on a rerun.
    with_poses=True also writes poses.txt (a copy of the true poses) for the "poses given" case.
    inattentive: the share of people who do not avoid the robot (sogm.simulator.crowd), as in
    `sogm nav`; with 0 nobody ever walks into the logging robot.
    gt=False leaves no truth behind (no gt/ folder): a log as a user's robot records it.
    """
    if sessions < 1 or frames < 1:
        raise SogmError(f"need sessions >= 1 and frames >= 1, got sessions={sessions}, frames={frames}")
    lidar = get_preset(preset)
    crowd_density(crowd)
    if not 0.0 <= inattentive <= 1.0:
        raise SogmError(f"inattentive must be a fraction in [0, 1], got {inattentive}")
    if Path(out).exists() and not Path(out).is_dir():
        raise SogmError("output exists and is not a directory", out)
    log = Log(out, create=True)
    bar = tqdm(total=sessions * frames, desc="simulate", unit="frame", disable=not progress)
    for s in range(sessions):
        sid = session_id(s)
        params = {"seed": int(seed), "frames": int(frames), "preset": preset, "crowd": str(crowd).upper(),
                  "session_index": s, "with_poses": bool(with_poses), "layout": layout,
                  "inattentive": float(inattentive), "gt": bool(gt)}
        root = log.root / "sessions" / sid
        if (root / "meta.json").exists():
            old = Session(root).meta
            if old.get("simulator") is not None:  # logs from before these options: nobody inattentive, truth kept
                old["simulator"] = {"inattentive": 0.0, "gt": True, **old["simulator"]}
            if old.get("simulator") == params and old.get("simulator_version") == SIM_VERSION:
                bar.update(frames)
                continue
            if old.get("simulator") != params:
                bar.close()
                raise SogmError(f"session {sid} was simulated with other arguments {old.get('simulator')}; "
                                "choose another --out or delete it", root)
        if root.exists():  # ours, interrupted or from an older simulator version: simulate it again
            shutil.rmtree(root)
        _simulate_session(Session(root), params, lidar, bar)
    bar.close()
    return log


def _simulate_session(session: Session, params: dict, lidar, bar) -> None:
    s, frames = params["session_index"], params["frames"]
    sim = Simulation(params["seed"], params["preset"], params["crowd"], s, autopilot=True,
                     duration=frames * lidar.period + FUTURE_HORIZON, layout=params["layout"],
                     inattentive=params["inattentive"])
    stamps, poses = [], []
    for _ in range(frames):
        stamps.append(sim.stamp)
        poses.append(sim.robot_pose)
        frame = sim.step()
        session.write_frame(frame)
        session.write_gt_labels(frame.stamp, sim.last_labels)
        sw = sim.last_sweep  # which person each dynamic point belongs to (column of agents.npz), else -1
        person = np.where(sw.labels == Label.DYNAMIC, sw.instance, -1).astype(np.int16)
        save_npy(session.root / "gt" / "instances" / f"{stamp_name(frame.stamp)}.npy", person)
        bar.update(1)
    for _ in range(int(round(FUTURE_HORIZON / lidar.period))):  # people keep walking past the last frame
        sim.step(render=False)
    stamps, poses = np.array(stamps), np.array(poses)
    session.write_poses(stamps, poses, gt=True)
    if params["with_poses"]:
        session.write_poses(stamps, poses, gt=False)
    save_npz(session.root / "gt" / "agents.npz", **sim.tracks())
    sim.world.save(session.root / "gt" / "world.json")
    meta = {"role": "map" if s == 0 else "run", "source": "simulator", "sensor": lidar.meta(),
            "simulator": params, "simulator_version": SIM_VERSION, "layout": sim.world.layout,
            "robot_radius": ROBOT_RADIUS, "people": sim.n_people, "frames": frames}
    if not params["gt"]:  # written like every session, so the sweeps are the same, then left out
        shutil.rmtree(session.root / "gt")
    session.write_meta(meta)
