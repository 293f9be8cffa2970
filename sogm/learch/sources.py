"""Demonstrations from logs: simulated pedestrians walking through each other, and a robot's own trajectory.

pedestrian_demos: the people of a simulated session are experts of walking through people. Their paths come from
    the simulator's truth, gt/agents.npz, and the building's from gt/world.json: here reading truth is legitimate,
    since these paths are the demonstrations themselves. Each person's track is cut into windows of `duration` s;
    the goal is where the window ends. A timestep's SOGM is what an oracle would forecast for that person: the map
    (permanent channel) and everyone else's true next 4 s (dynamic channel), in the person's frame (their
    heading); its terminal, the building's static cost-to-go to the goal. People walk faster than the robot:
    learn from them with `--set planner.v_max=1.8` (meta "planner_hint").
robot_demos: any log's robot trajectory, as a teleoperated demonstration: the poses `sogm annotate` estimated
    (annotation/<session>/poses.txt), the goal at the path's end; the SOGM of a timestep, the log's SOGM labels of
    that frame (`sogm sogm-labels`, built here when missing: the annotation's future, an oracle of what the
    robot later saw), its terminal from the SOGM's static channel (sogm.learch.planner.local_terminal).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.costmap.nav2 import disc_footprint
from sogm.costmap.risk import RiskConfig, static_risk
from sogm.data.annotation import annotation_poses
from sogm.data.log import Log
from sogm.labels.sogm_labels import build_sogm_labels, load_sogm
from sogm.learch.demos import Demonstration, quantise
from sogm.learch.planner import sample_world_field
from sogm.navigation.predictors import GtSOGM, Observation
from sogm.planning.astar import cost_to_go
from sogm.simulator.world import World
from sogm.tracking.perception import StaticMap, cell_centres_world

FAR = 1e6  # m: where the people who are not there are put


def _agents(session_root: Path) -> dict:
    path = session_root / "gt" / "agents.npz"
    if not path.is_file():
        raise SogmError("no pedestrian tracks (a simulated session's gt/agents.npz)", path)
    try:
        with np.load(path) as z:
            a = {k: z[k] for k in ("t", "xy", "present", "heading", "radius")}
    except (OSError, ValueError, KeyError) as e:
        raise SogmError(f"cannot read pedestrian tracks: {e}", path) from None
    xy = a["xy"]
    if xy.ndim != 3 or xy.shape[0] != len(a["t"]) or xy.shape[2] != 2 or a["present"].shape != xy.shape[:2] \
            or a["heading"].shape != xy.shape[:2] or a["radius"].shape != xy.shape[1:2]:
        raise SogmError(f"pedestrian tracks of inconsistent shapes: t {a['t'].shape}, xy {xy.shape}, present "
                        f"{a['present'].shape}", path)
    return a


def _windows(agents: dict, person: int, duration: float, min_path: float, horizon: float):
    """(first, last) track indices of each window of `duration` s in which the person is present throughout and
    walks at least min_path m; windows end at least `horizon` s (the SOGM's) before the tracks do."""
    t, xy, present = agents["t"], agents["xy"][:, person], agents["present"][:, person]
    out, start = [], 0
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    step = max(int(round(duration / dt)), 1)
    last = len(t) - 1 - int(round(horizon / dt))
    while start + step <= last:
        i0, i1 = start, start + step
        if present[i0:i1 + 1].all() and np.hypot(*np.diff(xy[i0:i1 + 1], axis=0).T).sum() >= min_path:
            out.append((i0, i1))
        start += step
    return out


def _pedestrian(agents, person, i0, i1, static_map, grid, period, ctg_args) -> Demonstration:
    t, xy, heading = agents["t"], agents["xy"], agents["heading"]
    others = agents["present"].astype(bool).copy()
    others[:, person] = False
    goal = xy[i1, person].copy()
    m = static_map
    goal_cell = np.rint((goal - m.origin) / m.resolution).astype(int)[::-1]
    risk, blocked, w_static = ctg_args
    ctg = cost_to_go(risk, goal_cell, blocked, m.resolution, weight=w_static)
    dt = float(np.median(np.diff(t)))
    every = max(int(round(period / dt)), 1)
    idx = np.arange(i0, i1 + 1, every)
    sogms, terminals = [], []
    for i in idx:
        pose = np.array([xy[i, person, 0], xy[i, person, 1], heading[i, person]])
        future_idx = np.minimum(i + np.arange(grid.n_steps), len(t) - 1)
        future = np.where(others[future_idx][..., None], xy[future_idx], FAR)
        builder = GtSOGM(m, lambda n, step, f=future: (f[:n], agents["radius"]), grid)
        sogms.append(quantise(builder.predict(Observation(float(t[i]), pose, [], dt), None)))
        terminals.append(sample_world_field(ctg, m.origin, m.resolution, cell_centres_world(pose, grid)))
    poses = np.stack([xy[idx, person, 0], xy[idx, person, 1], heading[idx, person]], -1)
    return Demonstration("pedestrian", t[idx].astype(np.float64), poses, goal, np.stack(sogms), grid.dl, grid.dt,
                         {}, t[i0:i1 + 1].astype(np.float64), xy[i0:i1 + 1, person].astype(np.float64),
                         np.stack(terminals).astype(np.float32))


def pedestrian_demos(log, session_id: str, period: float = 0.3, duration: float = 8.0, min_path: float = 3.0,
                     max_demos: int | None = None, grid: GridConfig | None = None, body_radius: float = 0.25,
                     w_static: float = 4.0) -> list[Demonstration]:
    """The simulated people of one session as demonstrations (see the module docstring)."""
    grid = grid or GridConfig()
    log = log if isinstance(log, Log) else Log(log)
    session = log.session(session_id)
    agents = _agents(session.root)
    world = World.load(session.root / "gt" / "world.json")
    occ, origin = world.occupancy(grid.dl)
    static_map = StaticMap(occ, origin, grid.dl)
    ctg_args = (static_risk(occ.astype(np.float32), RiskConfig(), grid.dl),
                binary_dilation(occ, structure=disc_footprint(body_radius, grid.dl)), w_static)
    horizon = grid.n_future * grid.dt
    out = []
    for person in range(agents["xy"].shape[1]):
        for i0, i1 in _windows(agents, person, duration, min_path, horizon):
            demo = _pedestrian(agents, person, i0, i1, static_map, grid, period, ctg_args)
            demo.meta = {"source": "gt/agents.npz", "log": str(log.root), "session": session_id, "person": person,
                         "planner_hint": {"v_max": 1.8, "robot_radius": body_radius}}
            out.append(demo)
            if max_demos is not None and len(out) >= max_demos:
                return out
    return out


def _yaw_pose(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def robot_demos(log, session_id: str, source: str = "annotation", period: float = 0.3,
                duration: float | None = None, grid: GridConfig | None = None,
                progress: bool = True) -> list[Demonstration]:
    """A log session's robot trajectory (annotation poses) as demonstrations, the goal at each one's end: the whole
    session, or pieces of `duration` s (see the module docstring)."""
    grid = grid or GridConfig()
    log = log if isinstance(log, Log) else Log(log)
    session = log.session(session_id)
    stamps = session.stamps
    poses = np.stack([_yaw_pose(T) for T in annotation_poses(log, session_id)])
    build_sogm_labels(log, session_id, source, grid, progress)
    length = duration if duration is not None else stamps[-1] - stamps[0] + 1.0
    out = []
    for start in np.arange(stamps[0], stamps[-1], length):
        inside = np.flatnonzero((stamps >= start - 1e-9) & (stamps < start + length - 1e-9))
        if len(inside) < 2:
            continue
        chosen, last = [], -np.inf
        for i in inside:
            if stamps[i] - last >= period - 1e-6:
                chosen.append(int(i))
                last = stamps[i]
        sogm, valid = zip(*(load_sogm(log, session_id, i, source, grid, return_valid=True) for i in chosen))
        meta = {"source": f"sogm labels ({source})", "log": str(log.root), "session": session_id,
                "frames": [int(inside[0]), int(inside[-1])]}
        out.append(Demonstration("robot", stamps[chosen].astype(np.float64), poses[chosen], poses[inside[-1], :2],
                                 quantise(np.stack(sogm)), grid.dl, grid.dt, meta, stamps[inside].astype(np.float64),
                                 poses[inside, :2], None, np.stack(valid)))
    if not out:
        raise SogmError("session too short for a demonstration", session.root)
    return out
