"""`simulate`: record a multi-session log with exact ground truth under sessions/<id>/gt/."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import save_npy, save_npz
from sogm.data.log import Frame, Log, Session, stamp_name
from sogm.simulator.crowd import check_behaviour, crowd_density
from sogm.simulator.lidar import get_preset
from sogm.simulator.robot import ROBOT_RADIUS
from sogm.simulator.simulation import Simulation

FUTURE_HORIZON = 4.0  # s of pedestrian tracks recorded past the last frame (for SOGM futures)
# Bumped whenever the same arguments would give different files: an older session is then re-simulated.
SIM_VERSION = 5
FIELDS = ("all", "xyzi", "xyz")
CONDITION_DEFAULTS = {"fields": "all", "ground": True, "crop": None, "fixed": False, "park": False, "rate_hz": None,
                      "crowd_behaviour": "random"}


def session_id(index: int) -> str:
    return f"s{index:02d}_{'map' if index == 0 else 'run'}"


def simulate(out: str | Path, sessions: int = 3, frames: int = 100, seed: int = 0, preset: str = "vlp32",
             crowd: str = "MEDIUM", progress: bool = True, with_poses: bool = False,
             layout: str | None = None, inattentive: float = 0.0, gt: bool = True, fields: str = "all",
             ground: bool = True, crop: float | None = None, fixed: bool = False, park: bool = False,
             rate_hz: float | None = None, crowd_behaviour: str = "random") -> Log:
    """Simulate `sessions` sessions of `frames` sweeps each into the log at `out`; returns the Log.

    Session 0 is the mapping session (few or no people), the rest are runs. Same arguments give
    byte-identical files. Finished sessions (same arguments) are skipped on a rerun.
    with_poses=True also writes poses.txt (a copy of the true poses) for the "poses given" case.
    inattentive: the share of people who do not avoid the robot (sogm.simulator.crowd), as in
    `sogm nav`; with 0 nobody ever walks into the logging robot.
    gt=False leaves no truth behind (no gt/ folder): a log as a user's robot records it.
    crowd_behaviour: "random" (goals drawn at random per session) or "intent" (the building's routines: places of
    interest, queues, groups, the same routines in every session of a seed; sogm.simulator.intent).

    Conditions of real recordings (the sweeps are rendered the same, then changed as a driver or an upstream
    filter would; gt labels stay index-aligned):
    fields: "all" (x y z time ring intensity), "xyzi" or "xyz": no per-point time, so each sweep is written
    deskewed to its stamp's sensor frame (as drivers that drop the time field do), no ring.
    ground=False: ground returns removed upstream. crop: returns beyond this range (m) removed.
    fixed: the sensor never moves (a tripod: no vibration either); park: the robot stands still for the middle
    half of each session. rate_hz: the lidar spinning at another rate (lidar.with_rate).
    """
    if sessions < 1 or frames < 1:
        raise SogmError(f"need sessions >= 1 and frames >= 1, got sessions={sessions}, frames={frames}")
    lidar = get_preset(preset if rate_hz is None else f"{preset}@{float(rate_hz):g}hz")
    crowd_density(crowd)
    check_behaviour(crowd_behaviour)
    if fields not in FIELDS:
        raise SogmError(f"fields must be one of {', '.join(FIELDS)}, got {fields!r}")
    if crop is not None and not (np.isfinite(crop) and crop > lidar.min_range):
        raise SogmError(f"crop must be a range above the lidar's minimum ({lidar.min_range} m), got {crop}")
    if fixed and park:
        raise SogmError("fixed and park exclude each other (a fixed sensor never drives)")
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
        # conditions only where asked for: the parameters (and meta.json) of every earlier option stay as they were
        extra = {"fields": fields, "ground": bool(ground), "crop": None if crop is None else float(crop),
                 "fixed": bool(fixed), "park": bool(park), "rate_hz": None if rate_hz is None else float(rate_hz),
                 "crowd_behaviour": crowd_behaviour}
        params.update({k: v for k, v in extra.items() if v != CONDITION_DEFAULTS[k]})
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


class _HeldTour:
    """The autopilot's tour with the robot standing still from `start` for `hold` s (the tour resumes after)."""

    def __init__(self, tour, start: float, hold: float):
        self.tour, self.start, self.hold = tour, start, hold

    def at(self, t):
        t = np.asarray(t, float)
        return self.tour.at(t - np.clip(t - self.start, 0.0, self.hold))


def _simulation(params: dict, lidar, frames: int) -> Simulation:
    s = params["session_index"]
    fixed = params.get("fixed", False)
    sim = Simulation(params["seed"], lidar.name, params["crowd"], s, autopilot=True,
                     duration=frames * lidar.period + FUTURE_HORIZON, layout=params["layout"],
                     inattentive=params["inattentive"], crowd_behaviour=params.get("crowd_behaviour", "random"),
                     **({"vibration_deg": 0.0} if fixed else {}))
    if fixed:  # on a tripod at the robot's start: the tour's first pose, for ever
        sim.trajectory = _HeldTour(sim.trajectory, 0.0, np.inf)
    elif params.get("park", False):  # drives a quarter of the session, stands for half of it, drives on
        sim.trajectory = _HeldTour(sim.trajectory, 0.25 * frames * lidar.period, 0.5 * frames * lidar.period)
    return sim


def _recorded(sweep, poses: np.ndarray, params: dict, period: float):
    """A rendered sweep as the recording holds it -> (Frame fields: points, time, ring, intensity; keep mask)."""
    keep = np.ones(len(sweep.points), bool)
    if not params.get("ground", True):
        keep &= sweep.labels != Label.GROUND
    if params.get("crop") is not None:
        keep &= np.linalg.norm(sweep.points, axis=1) <= params["crop"]
    pts = sweep.points
    fields = params.get("fields", "all")
    if fields == "all":
        return (pts[keep], sweep.time[keep], sweep.ring[keep], sweep.intensity[keep]), keep
    # no per-point time: deskewed to the sensor frame at the stamp (the sweep's first column)
    col = np.minimum((sweep.time[keep] / period * len(poses)).round().astype(np.int64), len(poses) - 1)
    rel = np.linalg.inv(poses[0]) @ poses  # (C, 4, 4) column poses in the stamp's sensor frame
    p = pts[keep].astype(np.float64)
    out = np.einsum("nij,nj->ni", rel[col, :3, :3], p) + rel[col, :3, 3]
    return (out.astype(np.float32), None, None, sweep.intensity[keep] if fields == "xyzi" else None), keep


def _simulate_session(session: Session, params: dict, lidar, bar) -> None:
    s, frames = params["session_index"], params["frames"]
    sim = _simulation(params, lidar, frames)
    stamps, poses = [], []
    for _ in range(frames):
        stamps.append(sim.stamp)
        poses.append(sim.robot_pose)
        frame = sim.step()
        sw = sim.last_sweep
        (pts, t, ring, inten), keep = _recorded(sw, sim.lidar.last_poses, params, lidar.period)
        session.write_frame(Frame(frame.stamp, pts, t, ring, inten))
        session.write_gt_labels(frame.stamp, sw.labels[keep])
        # which person each dynamic point belongs to (column of agents.npz), else -1
        person = np.where(sw.labels == Label.DYNAMIC, sw.instance, -1).astype(np.int16)[keep]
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
    if params.get("fields", "all") != "all":
        meta["sensor"]["points_frame"] = "sensor frame at the stamp (deskewed); no per-point time or ring"
    if not params["gt"]:  # written like every session, so the sweeps are the same, then left out
        shutil.rmtree(session.root / "gt")
    session.write_meta(meta)
