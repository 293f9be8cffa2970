"""A trained policy in the full simulator (`sogm nav --policy POLICY.zip`): the same episode as `sogm nav`'s
(NavSim: world, crowd, start, goal), the 3D lidar's sweeps instead of the planar scan.

The scan, for a "footprint" policy, is the sweep's returns between 0.15 and 1.9 m above the floor (the tracker's
obstacle band), projected to the plane and binned into the policy's beams (the nearest return per beam; max_range
where none falls), which sees the outlines the fast environment's "footprint" geometry holds; for a "slice" policy,
the returns of the lidar's horizontal (0 degree) ring, the world cut at the lidar's height. Each point is first
moved from the sensor's pose at its own time to the pose at the sweep's end (the commanded motion over the step),
where the policy is given the scan. The forecast observation uses the people the sweep returned from (its
labels), at their true velocity (an oracle perception), or the oracle's rollout; or, in place of the one the policy
was trained on, the tracker's or a trained network's forecast of the sweeps (sogm.rl.sweep_forecast, `sogm nav
--policy-forecast`). The crowd behaves as NavConfig.crowd_behaviour says. The robot knows its true pose; the
differential drive steps the simulator with drive "twist". As in NavEnv, a step that would take the robot's disc
into an obstacle is not driven (a bumper), and the crowd sees the robot's velocity after the bumper. Episodes are
measured as sogm.navigation.episode measures them.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.io import file_sha256, write_json
from sogm.inference.calibration import CALIBRATION_FILE
from sogm.navigation.config import NavConfig
from sogm.navigation.episode import ContactLog, EpisodeResult, EpisodeTrace
from sogm.navigation.runner import read_episode, run_jobs
from sogm.navigation.simenv import EPISODE_VERSION, NavSim
from sogm.rl import forecast
from sogm.rl.config import EnvConfig, RobotConfig
from sogm.rl.env import accelerate, command, move, observation, world_velocity
from sogm.rl.sweep_forecast import SweepForecast
from sogm.rl.train import load_policy
from sogm.simulator.robot import integrate_twist
from sogm.tracking.perception import yaw_rotation

BAND = (0.15, 1.9)  # m above the floor, as sogm.tracking.perception's obstacle band


def sweep_scan(points: np.ndarray, sensor_height: float, beams: int, max_range: float,
               band: tuple[float, float] | None = BAND) -> np.ndarray:
    """(B,) ranges of a sweep's points (N, 3) in the sensor frame: the nearest return per beam (beam i at
    2 pi i / B counter-clockwise from the sensor's x axis) among those `band` m above the floor (all with None),
    max_range where none."""
    p = points
    if band is not None:
        z = points[:, 2] + sensor_height
        p = points[(z >= band[0]) & (z <= band[1])]
    out = np.full(beams, float(max_range))
    if len(p):
        r = np.hypot(p[:, 0], p[:, 1])
        beam = np.rint(np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi / beams)).astype(int) % beams
        np.minimum.at(out, beam, np.minimum(r, max_range))
    return out


def deskew(points: np.ndarray, t: np.ndarray, r: RobotConfig, driven: np.ndarray, yaw: float,
           dt: float) -> np.ndarray:
    """Points (N, 3), each in the sensor frame at its time t (N,) s into a step of length dt driven at `driven`
    ((v, w) for the differential drive, the world velocity for the disc, whose heading `yaw` holds through the
    step) -> the same points in the sensor frame at the step's end."""
    out = np.array(points, np.float64)
    t = np.asarray(t, np.float64)
    if r.drive == "holonomic":  # a translation at a fixed heading: the sensor moves on by vel (dt - t)
        out[:, :2] -= (dt - t)[:, None] * (yaw_rotation(yaw).T @ np.asarray(driven, float))
        return out
    # the sensor's pose at t and at dt, both in its pose at the step's start
    xy_t, th_t = integrate_twist(np.zeros(2), 0.0, float(driven[0]), float(driven[1]), t)
    (xy_e,), (th_e,) = integrate_twist(np.zeros(2), 0.0, float(driven[0]), float(driven[1]), np.array([dt]))
    c, s = np.cos(th_t), np.sin(th_t)
    q = np.column_stack([c * out[:, 0] - s * out[:, 1], s * out[:, 0] + c * out[:, 1]]) + xy_t - xy_e
    ce, se = np.cos(th_e), np.sin(th_e)
    out[:, 0], out[:, 1] = ce * q[:, 0] + se * q[:, 1], -se * q[:, 0] + ce * q[:, 1]
    return out


def policy_scan(cfg: EnvConfig, sim, frame, driven: np.ndarray, yaw: float) -> np.ndarray:
    """The policy's scan (B,) from a step's sweep (`frame`, driven at `driven`, ending at heading `yaw`): its
    obstacle band ("footprint") or its horizontal ring ("slice"), deskewed to the step's end."""
    if cfg.scan.geometry == "slice":
        keep = frame.ring == _horizontal_ring(sim.preset)
    else:
        z = frame.points[:, 2] + sim.preset.height
        keep = (z >= BAND[0]) & (z <= BAND[1])
    pts = deskew(frame.points[keep], frame.time[keep], cfg.robot, driven, yaw, sim.dt)
    return sweep_scan(pts, sim.preset.height, cfg.scan.beams, cfg.scan.max_range, band=None)


def _horizontal_ring(preset) -> int:
    rings = [i for i, e in enumerate(preset.elevations_deg) if abs(e) < 1e-6]
    if not rings:
        raise SogmError(f"a 'slice' policy needs a horizontal ring, and lidar {preset.name!r} has none")
    return rings[0]


def policy_name(policy: Path) -> str:
    """A row name for a policy file: ppo-<its folder> for a training folder's policy.zip, else ppo-<its stem>."""
    policy = Path(policy)
    return f"ppo-{policy.parent.name if policy.stem == 'policy' else policy.stem}"


def episode_config(cfg: EnvConfig, nav: NavConfig) -> EnvConfig:
    """The policy's environment on `sogm nav`'s episodes: nav's time limit, goal, crowd and risk margin."""
    return dataclasses.replace(cfg, time_limit=nav.time_limit, goal_distance=nav.goal_distance,
                               risk_margin=nav.risk_margin,
                               goal_tolerance=nav.goal_tolerance, inattentive=nav.inattentive, preset=nav.preset)


def run_policy_episode(model, cfg: EnvConfig, seed: int, crowd: str, name: str,
                       trace: EpisodeTrace | None = None, nav: NavConfig | None = None,
                       forecast_from: str | None = None, run: str | None = None) -> EpisodeResult:
    """One `sogm nav` episode driven by the policy in the full simulator; fills `trace` (for sogm nav-view: the
    robot, the people and the map; a policy makes no plans) when given. nav: the crowd's behaviour, and with
    forecast_from ("tracker", "network" with its trained `run`) the perception and network latency of the forecast
    read from the sweeps in place of the policy's own source."""
    nav = nav or NavConfig()
    env = NavSim(seed, crowd, cfg.preset, goal_distance=cfg.goal_distance, inattentive=cfg.inattentive,
                 crowd_behaviour=nav.crowd_behaviour)
    sweeps = None if forecast_from is None else SweepForecast(forecast_from, cfg.forecast, env, nav, run)
    if trace is not None:
        trace.goal, trace.people_radius, trace.dt = env.goal.copy(), env.people()[1], env.dt
        m0 = env.true_map
        trace.map_occupied, trace.map_origin, trace.map_resolution = m0.occupied, m0.origin, m0.resolution
        trace.true_map_occupied = m0.occupied
    r, sim = cfg.robot, env.sim
    if r.drive == "diff":
        sim.drive = "twist"  # Simulation reads it at every step: (v, w) commands from here on
    vel, dt = np.zeros(2), env.dt
    frame = _first_sweep(sim)
    driven = np.zeros(2)  # what the last step was driven at: its sweep's motion
    m = _Measures(dt, cfg.risk_margin)
    spent, success = 0.0, False
    for k in range(int(round(cfg.time_limit / dt))):
        pose = env.true_pose
        scan = policy_scan(cfg, sim, frame, driven, pose[2])
        if sweeps is not None:
            sweeps.observe(frame, env.T_world_sensor, k, dt)
            grid = sweeps.grids(k, env.time, pose, dt)
        else:
            grid = _forecast(cfg, env, pose, vel) if cfg.forecast.source != "none" else None
        t0 = time.perf_counter()
        action, _ = model.predict(observation(cfg, scan, pose, vel, env.goal, grid), deterministic=True)
        spent += time.perf_counter() - t0
        vel = accelerate(r, vel, command(r, action, pose[2]), dt)
        nxt, _ = move(r, pose[:2], pose[2], vel, dt)
        bumped = float(sim.world.clearance(nxt[None])[0]) < r.radius
        if bumped:  # the bumper, before the crowd's step: people see the robot stopped (as in NavEnv)
            vel = np.zeros(2)
        prev = env.true_xy
        wv = world_velocity(r, pose[2], vel)
        driven = vel.copy() if r.drive == "diff" else wv
        frame = sim.step((float(driven[0]), float(driven[1])))
        m.step(env, prev, float(np.hypot(*wv)), bumped)
        if trace is not None:
            trace.t.append(env.time)
            trace.robot_xy.append(env.true_xy)
            trace.believed_xy.append(env.true_xy)
            trace.people_xy.append(env.people()[0])
        if np.hypot(*(env.goal - env.true_xy)) < cfg.goal_tolerance:
            success = True
            break
    n = max(m.steps, 1)
    return EpisodeResult(seed, env.crowd_level, name, int(sim.n_people), success,
                         env.time if success else cfg.time_limit, 100.0 * m.collisions / n, 100.0 * m.risky / n,
                         100.0 * m.stopped / n, 100.0 * m.contact / n, m.length, m.steps,
                         1e3 * spent / n, m.contacts.events,
                         network_ms=0.0 if sweeps is None else 1e3 * sweeps.network_s / n)


def _first_sweep(sim):
    """The sweep the policy starts from, standing still, with the simulation left at its start (time 0, the
    crowd as it begins), so that the episode's clock and steps count as NavEnv's and sogm nav's do."""
    snap = sim.snapshot()
    frame = sim.step((0.0, 0.0), render=True)
    sweep = sim.last_sweep
    sim.restore(snap)
    sim.last_sweep = sweep  # the linear forecast reads the people it returned from
    return frame


def _forecast(cfg: EnvConfig, env: NavSim, pose: np.ndarray, vel: np.ndarray) -> np.ndarray:
    f, crowd = cfg.forecast, env.sim.crowd
    centres = forecast.grid_centres(f)
    if f.source == "oracle":
        fut = forecast.oracle_futures(f, env, pose[:2], world_velocity(cfg.robot, pose[2], vel), env.dt)
        return forecast.draw(centres, f, pose, fut, crowd.radius)
    sw = env.sim.last_sweep
    seen = np.unique(sw.instance[sw.labels == Label.DYNAMIC]) if sw is not None else np.zeros(0, int)
    fut = forecast.linear_futures(f, crowd.state.xy, crowd.state.vel, seen)
    return forecast.draw(centres, f, pose, fut, crowd.radius[seen])


class _Measures:
    """sogm nav's per-step metrics (sogm.navigation.episode) on the true robot."""

    def __init__(self, dt: float, risk_margin: float):
        self.steps = self.collisions = self.risky = self.stopped = self.contact = 0
        self.length = 0.0
        self.contacts = ContactLog(dt)
        self.margin = risk_margin

    def step(self, env: NavSim, prev: np.ndarray, speed: float, bumped: bool) -> None:
        """bumped: the bumper held the robot back this step, which counts as touching the obstacle (as NavEnv
        counts it)."""
        self.steps += 1
        self.length += float(np.hypot(*(env.true_xy - prev)))
        gaps = env.person_gaps()
        nearest = float(gaps.min(initial=np.inf))
        self.collisions += nearest < 0
        self.risky += nearest < self.margin
        self.stopped += speed < 0.05
        self.contact += bumped or env.static_clearance() < 0
        if nearest < 0 or self.contacts.touching:
            a = env.sim.agents()
            self.contacts.update(env.time, gaps, env.true_xy, env.true_pose[2], speed, a["xy"], a["vel"],
                                 a["heading"], env.sim.crowd.inattentive)


def run_policy_many(policy: Path, plan: list[tuple[int, str]], nav: NavConfig, out: Path | None,
                    progress: bool = True, traces: bool = False, forecast_from: str | None = None,
                    run: str | None = None, workers: int = 1) -> tuple[str, list[EpisodeResult]]:
    """`sogm nav --policy`: the policy on every episode of the plan, each written to OUT/<name>/<seed>_<crowd>.json
    as it ends and reused by a rerun (OUT/<name>/config.json records the policy file, its content's sha256, the
    settings and the episode version; others are refused), with its trace beside it (<seed>_<crowd>.trace.npz)
    when `traces`. forecast_from: "tracker" or "network" (with its `run`) reads the policy's forecast from the
    sweeps (sogm.rl.sweep_forecast; the row is named <name>+<source>). workers: episodes run at once, in processes.
    -> (the row's name, the results in plan order)."""
    _, cfg = _loaded_policy(str(policy), file_sha256(Path(policy), "policy"))  # checked before any episode runs
    cfg = episode_config(cfg, nav)
    if forecast_from is not None and cfg.forecast.source == "none":
        raise SogmError(f"--policy-forecast {forecast_from}: this policy reads no forecast (trained without "
                        "--forecast)", policy)
    name = policy_name(policy) + (f"+{forecast_from}" if forecast_from else "")
    folder = None if out is None else Path(out) / name
    if folder is not None:
        _record_settings(folder / "config.json", Path(policy), cfg, nav, forecast_from, run)
    paths = [None if folder is None else folder / f"{seed:04d}_{crowd}.json" for seed, crowd in plan]
    done = {i: read_episode(p) for i, p in enumerate(paths) if p is not None and p.exists()}
    jobs = [(str(policy), cfg, seed, crowd, name, traces, paths[i], nav, forecast_from, run)
            for i, (seed, crowd) in enumerate(plan) if i not in done]
    bar = tqdm(total=len(plan), initial=len(done), desc=f"nav {name}", unit="ep", disable=not progress)
    new = []
    for r in run_jobs(_policy_job, jobs, workers):  # each episode written as it ends
        new.append(r)
        bar.update()
    bar.close()
    fresh = iter(new)
    return name, [done[i] if i in done else next(fresh) for i in range(len(plan))]


@lru_cache(maxsize=2)
def _loaded_policy(policy: str, sha256: str):
    """(model, EnvConfig) loaded once per process and file content (a policy retrained in place is loaded again):
    the episodes run here share the parent's, each worker process loads its own."""
    return load_policy(Path(policy))


def _policy_job(job) -> EpisodeResult:
    policy, cfg, seed, crowd, name, traces, path, nav, forecast_from, run = job
    tr = EpisodeTrace() if traces and path is not None else None
    model, _ = _loaded_policy(policy, file_sha256(Path(policy), "policy"))
    r = run_policy_episode(model, cfg, seed, crowd, name, tr, nav, forecast_from, run)
    if path is not None:
        if tr is not None:
            tr.save(path.with_suffix(".trace.npz"))
        write_json(path, asdict(r))
    return r


def _record_settings(recorded: Path, policy: Path, cfg: EnvConfig, nav: NavConfig, forecast_from: str | None,
                     run: str | None) -> None:
    """Write a policy's episodes' settings, refusing a folder run with another policy (a policy.zip retrained in
    place is another policy: its sha256 differs), other settings or another episode version. The crowd's behaviour
    and a forecast read from the sweeps are recorded where they are not the defaults, so older folders resume."""
    settings = {"policy": str(policy.resolve()), "policy_sha256": file_sha256(policy, "policy"), "env": asdict(cfg),
                "episode_version": EPISODE_VERSION}
    if nav.crowd_behaviour != "random":
        settings["crowd_behaviour"] = nav.crowd_behaviour
    if forecast_from is not None:
        settings["forecast_from"] = {"source": forecast_from, "run": None if run is None else str(Path(run).resolve()),
                                     "nav": asdict(nav)}
        if run is not None and (calibration := Path(run) / CALIBRATION_FILE).exists():
            settings["forecast_from"]["calibration_sha256"] = file_sha256(calibration, "calibration")
    settings = json.loads(json.dumps(settings))
    if recorded.exists():
        try:
            old = json.loads(recorded.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SogmError(f"corrupt settings of these episodes ({e}); delete it or choose a new --out",
                            recorded) from None
        if not isinstance(old, dict) or old.get("episode_version", 1) != EPISODE_VERSION:
            raise SogmError(f"these episodes are of another episode version than this sogm's {EPISODE_VERSION}; "
                            "choose a new --out", recorded)
        if old.get("policy_sha256") != settings["policy_sha256"]:
            raise SogmError(f"these episodes were run with another policy file (its content differs from "
                            f"{policy}'s now: retrained?); choose a new --out", recorded)
        if old != settings:
            raise SogmError("these episodes were run with another policy or settings; choose a new --out", recorded)
    write_json(recorded, settings)
