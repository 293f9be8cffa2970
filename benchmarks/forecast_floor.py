"""How well people's next seconds can be foreseen, by what a forecaster knows about them.

Displacement error of forecasts of the simulated walkers from their true present state (perfect perception),
against where they really go, at 0.5, 1, 2 and 4 s:

    constant velocity   the present velocity, held (LinSOGM's model, and GtLinSOGM's)
    constant turn       the present velocity turning at the rate of the last 0.5 s (at most 1 rad/s, 45 deg)
    off the walls       constant velocity, turning the least that keeps a person clear of the static map
    interactions        everyone rolled forward together with the simulator's own ORCA model, walls included,
                        each wanting to keep their present velocity: how people avoid each other, not where
                        they are going
    intent              each person walked down their true goal's distance field at their preferred speed, as
                        if alone: where they are going, not how they avoid each other
    intent from the present velocity   the same, but each person's velocity turns from the present one towards
                        the field's with a 0.5 s time constant (a social-force model's relaxation)
    inferred goals      no oracle: 40 candidate goals spread over the robot's map (farthest-point sampling of its
                        free space); each walker's goal is the candidate whose shortest-path field their last 1 s of
                        motion followed best; then walked down that field at their present speed, turning from
                        the present velocity with a 2 s time constant (planning-based prediction)

The truth is the simulator with the robot standing at its start (people make way for it as for anyone).
Walkers are the people moving faster than 0.3 m/s at the forecast's start, sampled every 0.5 s.

    .venv/bin/python benchmarks/forecast_floor.py [--episodes 12] [--seed 100] [--seconds 60]     # ~1 min
    .venv/bin/python benchmarks/forecast_floor.py --nav OUT --episodes 204 [--forecast inferred]     # 9-10 min

With --nav the robot navigates (sogm nav's episodes, replanning every 0.2 s, latency 0.1 s) with one of the
intent forecasts in place of GtBlindSOGM's rollout, every person (the occluded ones too) forecast from their true
present state, as GtLinSOGM does; the episodes go to OUT/FORECAST/gtblindsogm.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator
from sogm.navigation.runner import episode_plan, run_many
from sogm.navigation.stats import summarise, table

HORIZONS = (0.5, 1.0, 2.0, 4.0)  # s
N_STEPS = 41  # the SOGM horizon: 4 s at the simulator's 0.1 s
WALKING = 0.3  # m/s
NAV_VARIABLE = "SOGM_BENCH_FLOOR_FORECAST"  # how --nav's spawned workers learn the forecast


def constant_velocity(xy, vel, dt):
    return xy[None] + (np.arange(N_STEPS) * dt)[:, None, None] * vel[None]


def constant_turn(xy, vel, turn_rate, dt, max_rate=1.0, max_turn=np.pi / 4):
    heading, speed = np.arctan2(vel[:, 1], vel[:, 0]), np.hypot(vel[:, 0], vel[:, 1])
    rate, turned, p, out = np.clip(turn_rate, -max_rate, max_rate), np.zeros(len(xy)), xy.copy(), [xy.copy()]
    for _ in range(N_STEPS - 1):
        step = np.where(np.abs(turned) < max_turn, rate * dt, 0.0)
        heading, turned = heading + step, turned + step
        p = p + dt * speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        out.append(p.copy())
    return np.stack(out)


def off_the_walls(xy, vel, radius, static_map, dt):
    """Each step keeps the speed and turns the least (in 10 deg steps, up to 90) that does not bring a person
    nearer a wall than their radius (or nearer than now, when already closer); stops when nothing does."""
    turns = [0.0] + [s * np.deg2rad(a) for a in range(10, 91, 10) for s in (1, -1)]
    p, v, out = xy.copy(), vel.copy(), [xy.copy()]
    for _ in range(N_STEPS - 1):
        here, new_v, found = static_map.distance(p), np.zeros_like(v), np.zeros(len(p), bool)
        for a in turns:
            c, s = np.cos(a), np.sin(a)
            cand = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], -1)
            d = static_map.distance(p + cand * dt)
            take = ((d >= radius) | (d >= here)) & ~found
            new_v[take], found = cand[take], found | take
        v = new_v
        p = p + v * dt
        out.append(p.copy())
    return np.stack(out)


def interactions(crowd, xy, vel, dt):
    import pyrvo

    # the simulator's ORCA settings (sogm.simulator.crowd), with the present velocity as the wish
    sim = pyrvo.RVOSimulator(dt, 3.0, 10, 2.0, 0.4, 0.3, 2.5)
    for a in range(len(xy)):
        sim.add_agent((float(xy[a, 0]), float(xy[a, 1])))
        sim.set_agent_radius(a, float(crowd.radius[a]))
        sim.set_agent_max_speed(a, float(max(1.2 * np.hypot(*vel[a]), 0.1)))
        sim.set_agent_velocity(a, (float(vel[a, 0]), float(vel[a, 1])))
    for poly in crowd._obstacle_polygons():
        sim.add_obstacle(poly)
    sim.process_obstacles()
    out = [xy.copy()]
    for _ in range(N_STEPS - 1):
        for a in range(len(xy)):
            sim.set_agent_pref_velocity(a, (float(vel[a, 0]), float(vel[a, 1])))
        sim.do_step()
        out.append(np.array([[q.x, q.y] for q in (sim.get_agent_position(a) for a in range(len(xy)))]))
    return np.stack(out)


def intent(crowd, xy, vel, dt, relaxation=None, n_steps=N_STEPS):
    """relaxation (s): the velocity turns from the present one towards the goal field's with this time
    constant (a social-force model's, ~0.5 s), instead of taking the field's at once."""
    walking = np.hypot(vel[:, 0], vel[:, 1]) > WALKING
    p, v, out = xy.copy(), vel.copy(), [xy.copy()]
    for _ in range(n_steps - 1):
        direction, _ = crowd._wayfinding(p)  # down each person's own goal field
        wish = (walking * crowd.pref_speed)[:, None] * direction
        v = wish if relaxation is None else v + (wish - v) * min(1.0, dt / relaxation)
        p = p + v * dt
        out.append(p.copy())
    return np.stack(out)


_PROBES = np.stack([np.cos(np.arange(16) * np.pi / 8), np.sin(np.arange(16) * np.pi / 8)], -1)


def goal_fields(static_map, n_goals: int, rng) -> np.ndarray:
    """(K, H, W) shortest-path distance (m) to K candidate goals spread over the map's free space."""
    from scipy.ndimage import binary_dilation

    from sogm.costmap.nav2 import disc_footprint
    from sogm.planning.astar import cost_to_go

    blocked = binary_dilation(static_map.occupied, structure=disc_footprint(0.25, static_map.resolution))
    free = np.argwhere(~blocked)
    picked, nearest = [int(rng.integers(len(free)))], np.full(len(free), np.inf)
    for _ in range(n_goals - 1):  # farthest-point sampling
        nearest = np.minimum(nearest, np.hypot(*(free - free[picked[-1]]).T))
        picked.append(int(np.argmax(nearest)))
    zero = np.zeros(blocked.shape)
    return np.stack([cost_to_go(zero, tuple(free[i]), blocked, static_map.resolution, weight=0.0)
                     for i in picked]).astype(np.float32)


def downhill(fields, static_map, xy, probe=0.5) -> np.ndarray:
    """(K, N, 2) unit direction down each field at each point: the best of 16 probes `probe` m away."""
    ij = np.rint((xy[:, None] + probe * _PROBES[None] - static_map.origin) / static_map.resolution).astype(int)
    h, w = static_map.occupied.shape
    d = fields[:, np.clip(ij[..., 1], 0, h - 1), np.clip(ij[..., 0], 0, w - 1)]  # (K, N, 16)
    return _PROBES[np.argmin(d, -1)] * np.isfinite(d).any(-1)[..., None]


def inferred_goals(fields, static_map, xy_hist, vel_hist, dt, relaxation=2.0, n_steps=N_STEPS):
    """xy_hist, vel_hist (L, N, 2): the walkers' last L states, the newest last."""
    follow = 0.0
    for p, v in zip(xy_hist, vel_hist):
        speed = np.hypot(v[:, 0], v[:, 1])
        follow = follow + (downhill(fields, static_map, p) * (v / np.maximum(speed, 1e-6)[:, None])[None]).sum(-1) \
            * (speed > WALKING)[None]
    goal, rows = np.argmax(follow, 0), np.arange(xy_hist.shape[1])
    p, v, out = xy_hist[-1].copy(), vel_hist[-1].copy(), [xy_hist[-1].copy()]
    speed = np.hypot(v[:, 0], v[:, 1])[:, None]
    for _ in range(n_steps - 1):
        wish = downhill(fields[goal], static_map, p)[rows, rows] * speed
        v = v + (wish - v) * min(1.0, dt / relaxation)
        p = p + v * dt
        out.append(p.copy())
    return np.stack(out)


def episode_errors(seed: int, crowd_level: str, seconds: float) -> dict[str, np.ndarray]:
    """{forecast: (N_STEPS, walkers) displacement error (m)} over one world's samples."""
    from sogm.navigation.simenv import NavSim

    env = NavSim(seed, crowd_level)
    dt, crowd = env.dt, env.sim.crowd
    steps, every, lag = int(round(seconds / dt)), int(round(0.5 / dt)), int(round(0.5 / dt))
    history = int(round(1.0 / dt))  # s of motion the goal inference reads
    xy_hist, vel_hist, forecasts = [], [], []
    for k in range(steps + N_STEPS):
        people = env.sim.agents()
        xy_hist.append(people["xy"])
        vel_hist.append(people["vel"])
        if max(lag + 2, history) <= k < steps and k % every == 0:  # the rollouts need the crowd as it is now
            forecasts.append((k, interactions(crowd, people["xy"], people["vel"], dt),
                              intent(crowd, people["xy"], people["vel"], dt),
                              intent(crowd, people["xy"], people["vel"], dt, relaxation=0.5)))
        env.step(np.zeros(2), render=False)
    xy_hist, vel_hist = np.stack(xy_hist), np.stack(vel_hist)
    radius = env.sim.agents()["radius"]
    fields = goal_fields(env.static_map, 40, np.random.default_rng(seed))
    errors: dict[str, list] = {}
    for k, f_interactions, f_intent, f_relaxed in forecasts:
        xy, vel = xy_hist[k], vel_hist[k]
        walking = np.hypot(vel[:, 0], vel[:, 1]) > WALKING
        if not walking.any():
            continue
        # turn rate: heading change between the velocities over the last 0.2 s, now and 0.5 s ago
        v_now = (xy_hist[k] - xy_hist[k - 2]) / (2 * dt)
        v_then = (xy_hist[k - lag] - xy_hist[k - lag - 2]) / (2 * dt)
        dh = (np.arctan2(v_now[:, 1], v_now[:, 0]) - np.arctan2(v_then[:, 1], v_then[:, 0]) + np.pi) % (2 * np.pi)
        rate = np.where(np.hypot(v_then[:, 0], v_then[:, 1]) > WALKING, (dh - np.pi) / (lag * dt), 0.0)
        w = walking
        forecast = {"constant velocity": constant_velocity(xy[w], vel[w], dt),
                    "constant turn": constant_turn(xy[w], vel[w], rate[w], dt),
                    "off the walls": off_the_walls(xy[w], vel[w], radius[w], env.static_map, dt),
                    "interactions": f_interactions[:, w], "intent": f_intent[:, w],
                    "intent from the present velocity": f_relaxed[:, w],
                    "inferred goals": inferred_goals(fields, env.static_map, xy_hist[k - history + 1:k + 1, w],
                                                     vel_hist[k - history + 1:k + 1, w], dt)}
        truth = xy_hist[k:k + N_STEPS, w]
        for name, f in forecast.items():
            errors.setdefault(name, []).append(np.hypot(*(f - truth).transpose(2, 0, 1)))
    return {name: np.concatenate(e, 1) for name, e in errors.items()}


def _nav_future(self, n_steps: int, dt: float):
    """Navigator.future_without_robot for --nav: the forecast named by NAV_VARIABLE, from the true present."""
    people, env = self.env.sim.agents(), self.env
    if os.environ[NAV_VARIABLE] == "intent":
        return intent(env.sim.crowd, people["xy"], people["vel"], dt, 0.5, n_steps), people["radius"]
    if not hasattr(self, "goal_fields"):  # once per episode; then the states of the last 1 s of replans
        self.goal_fields, self.people_seen = goal_fields(env.static_map, 40, np.random.default_rng(env.seed)), []
    self.people_seen = [(t, xy, v) for t, xy, v in self.people_seen if t > env.time - 1.0 + 1e-6]
    self.people_seen.append((env.time, people["xy"], people["vel"]))
    xy_hist, vel_hist = (np.stack([s[i] for s in self.people_seen]) for i in (1, 2))
    return inferred_goals(self.goal_fields, env.static_map, xy_hist, vel_hist, dt, n_steps=n_steps), people["radius"]


if NAV_VARIABLE in os.environ:  # in the worker processes of --nav (spawned: they re-import this file)
    Navigator.future_without_robot = _nav_future


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=12, help="worlds (seeds), crowd levels cycling as in sogm nav")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated per world")
    ap.add_argument("--nav", type=Path, metavar="OUT",
                    help="instead, navigate with --forecast as the oracle of `sogm nav --predictor gtblindsogm`, "
                         "into OUT/FORECAST/gtblindsogm (the episodes of sogm nav: --episodes 204 for the "
                         "reference table)")
    ap.add_argument("--forecast", choices=("intent", "inferred"), default="intent",
                    help="with --nav: intent from the present velocity, or inferred goals")
    ap.add_argument("--workers", type=int, default=2, help="with --nav")
    args = ap.parse_args()
    if args.nav:
        os.environ[NAV_VARIABLE] = args.forecast
        Navigator.future_without_robot = _nav_future  # for episodes run in this process (one worker)
        cfg = NavConfig(replan_period=0.2, latency=0.1)
        rows = {args.forecast: summarise(run_many("gtblindsogm", episode_plan(args.episodes, args.seed), cfg,
                                                  args.nav / args.forecast, workers=args.workers))}
        print(table(rows))
        return
    pooled: dict[str, list] = {}
    for seed, crowd in episode_plan(args.episodes, args.seed):
        errors = episode_errors(seed, crowd, args.seconds)
        for name, e in errors.items():
            pooled.setdefault(name, []).append(e)
        cv = errors["constant velocity"]
        print(f"world {seed} {crowd}: {cv.shape[1]} walker samples, constant velocity off by "
              f"{cv[10].mean():.2f} m at 1 s", flush=True)
    idx = [int(round(h / 0.1)) for h in HORIZONS]
    cv = np.concatenate(pooled["constant velocity"], 1)
    print(f"\n{cv.shape[1]} walker samples over {args.episodes} worlds; mean (median) error in m, and the mean "
          "against constant velocity's")
    print("| forecast | " + " | ".join(f"{h:g} s" for h in HORIZONS) + " | "
          + " | ".join(f"/ CV at {h:g} s" for h in HORIZONS) + " |")
    print("|---|" + "---|" * (2 * len(HORIZONS)))
    for name, es in pooled.items():
        e = np.concatenate(es, 1)
        cells = [f"{e[i].mean():.3f} ({np.median(e[i]):.3f})" for i in idx]
        ratios = [f"{e[i].mean() / cv[i].mean():.2f}x" for i in idx]
        print(f"| {name} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")


if __name__ == "__main__":
    main()
