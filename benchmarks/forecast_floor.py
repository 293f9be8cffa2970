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

Learnt from the building's past sessions (--past-sessions, 3 by default: sessions 2-4 of the same world, of
--seconds each, their true tracks as a perfect tracker would log them; the forecasts are scored on session 1;
benchmarks/building_prior.py):
    building flows      per 0.5 m cell and 45 deg heading bin, how the velocity of people walking there that way
                        changed over the next 0.5 s, added to the present velocity (constant velocity where the
                        cell was never walked that way)
    inferred places     goals among the places where people stood still for 1 s or more (clustered), the one whose
                        field the last 1 s of motion followed best, more visited ones first; walked down its field at
                        the present speed, slowing on the last metre and stopping there, as much as the guess is sure
    learnt destinations the same, the goal scored by where people walking through the cell that way went next
    learnt routines     the same, the goal scored by which place people went to after the place they last stood at

Both crowd behaviours (--crowd-behaviour random intent) are forecast by default, and printed side by side with
intervals from resampling whole worlds.

The truth is the simulator with the robot standing at its start (people make way for it as for anyone).
Walkers are the people moving faster than 0.3 m/s at the forecast's start, sampled every 0.5 s.

    .venv/bin/python benchmarks/forecast_floor.py [--episodes 12] [--seed 100] [--seconds 60]     # ~10 min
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
from tqdm import tqdm

from sogm.navigation.config import NavConfig
from sogm.navigation.episode import Navigator
from sogm.navigation.runner import episode_plan, run_many
from sogm.navigation.stats import summarise, table
from sogm.simulator.crowd import BEHAVIOURS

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


def place_fields(static_map, points: np.ndarray) -> np.ndarray:
    """(M, H, W) shortest-path distance (m) to each of the points (M, 2) over the map's free space."""
    from scipy.ndimage import binary_dilation

    from sogm.costmap.nav2 import disc_footprint
    from sogm.planning.astar import cost_to_go

    blocked = binary_dilation(static_map.occupied, structure=disc_footprint(0.25, static_map.resolution))
    free = np.argwhere(~blocked)
    ij = np.rint((points - static_map.origin) / static_map.resolution).astype(int)[:, ::-1]
    cells = [tuple(free[np.argmin(np.abs(free - c).sum(1))]) for c in ij]  # the nearest free cell of each
    zero = np.zeros(blocked.shape)
    return np.stack([cost_to_go(zero, c, blocked, static_map.resolution, weight=0.0) for c in cells]).astype(np.float32)


def inferred_places(fields, log_prior, static_map, xy_hist, vel_hist, dt, follow_weight=1.0, relaxation=1.0,
                    n_steps=N_STEPS):
    """Goals among the places learnt from past sessions (fields (M, H, W)): the most likely one given the last L
    states (L, N, 2), scored by how well the motion followed its field (summed cosines, times follow_weight) plus
    log_prior (M, N) (the places' visit shares, or where people walking here this way went next); then walked down
    that field at the present speed, slowing on the last metre, stopping there."""
    follow = 0.0
    for p, v in zip(xy_hist, vel_hist):
        speed = np.hypot(v[:, 0], v[:, 1])
        follow = follow + (downhill(fields, static_map, p) * (v / np.maximum(speed, 1e-6)[:, None])[None]).sum(-1) \
            * (speed > WALKING)[None]
    score = follow_weight * follow + log_prior
    goal, rows = np.argmax(score, 0), np.arange(xy_hist.shape[1])
    # as sure as the posterior of the best place: an unsure guess stays nearer constant velocity
    sure = (1.0 / np.exp(score - score.max(0, keepdims=True)).sum(0))[:, None]
    p, v, out = xy_hist[-1].copy(), vel_hist[-1].copy(), [xy_hist[-1].copy()]
    speed = np.hypot(v[:, 0], v[:, 1])[:, None]
    h, w = static_map.occupied.shape
    for _ in range(n_steps - 1):
        ij = np.rint((p - static_map.origin) / static_map.resolution).astype(int)
        left = fields[goal, np.clip(ij[:, 1], 0, h - 1), np.clip(ij[:, 0], 0, w - 1)]
        slow = np.clip(np.where(np.isfinite(left), left, 9.0) - 0.3, 0.0, 1.0)[:, None]
        wish = downhill(fields[goal], static_map, p)[rows, rows] * speed * slow
        v = v + sure * (wish - v) * min(1.0, dt / relaxation)
        p = p + v * dt
        out.append(p.copy())
    return np.stack(out)


def session(seed: int, crowd_level: str, behaviour: str, index: int):
    """The simulated session the forecasts are scored on (index 1: the world and robot start of sogm nav's episode
    for this seed, with this crowd behaviour and no inattentive people; the robot stands at its start) or learnt
    from (other indices), and its true static map at 0.12 m (NavSim's true_map)."""
    from sogm.simulator import Simulation
    from sogm.tracking.perception import StaticMap

    sim = Simulation(seed=seed, preset="vlp32", crowd=crowd_level, session_index=index, drive="xy",
                     crowd_behaviour=behaviour)
    return sim, StaticMap(*sim.occupancy_grid(0.12), 0.12)


def tracks(sim, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, A, 2) people's xy and velocity over `steps` steps, the robot standing."""
    xy, vel = [], []
    for _ in range(steps):
        people = sim.agents()
        xy.append(people["xy"])
        vel.append(people["vel"])
        sim.step((0.0, 0.0), render=False)
    return np.stack(xy), np.stack(vel)


def building_prior(seed: int, crowd_level: str, behaviour: str, seconds: float, sessions=(2, 3, 4)) -> dict:
    """What past sessions of the building show (true tracks of `sessions`, none of them the one scored)."""
    from building_prior import Destinations, FlowPrior, Transitions, learnt_places

    flows, xys, vels = None, [], []
    for index in sessions:
        sim, _ = session(seed, crowd_level, behaviour, index)
        xy, vel = tracks(sim, int(round(seconds / sim.dt)))
        flows = flows or FlowPrior(sim.world.bounds, dt=sim.dt)
        flows.fit(xy, vel)
        xys.append(xy)
        vels.append(vel)
    places, share = learnt_places(np.concatenate(xys, 1), np.concatenate(vels, 1), sim.dt)  # sessions side by side
    destinations = Destinations(FlowPrior(sim.world.bounds, cell=1.5, dt=sim.dt), places, share)
    transitions = Transitions(places, share)
    for xy, vel in zip(xys, vels):
        destinations.fit(xy, vel, sim.dt)
        transitions.fit(xy, vel, sim.dt)
    return {"flows": flows, "places": places, "share": share, "destinations": destinations,
            "transitions": transitions}


def _rollouts(crowd, people, dt):
    """The forecasts that need the live crowd (its ORCA model or its true goals) at the forecast's start."""
    return (interactions(crowd, people["xy"], people["vel"], dt), intent(crowd, people["xy"], people["vel"], dt),
            intent(crowd, people["xy"], people["vel"], dt, relaxation=0.5))


def episode_errors(seed: int, crowd_level: str, seconds: float, behaviour: str = "random",
                   prior: dict | None = None) -> dict[str, np.ndarray]:
    """{forecast: (N_STEPS, walkers) displacement error (m)} over one world's samples. prior: building_prior's,
    for the forecasts that learn from the building's past sessions."""
    sim, static_map = session(seed, crowd_level, behaviour, 1)
    dt, crowd = sim.dt, sim.crowd
    steps, every, lag = int(round(seconds / dt)), int(round(0.5 / dt)), int(round(0.5 / dt))
    history = int(round(1.0 / dt))  # s of motion the goal inference reads
    xy_hist, vel_hist, forecasts = [], [], []
    for k in range(steps + N_STEPS):
        people = sim.agents()
        xy_hist.append(people["xy"])
        vel_hist.append(people["vel"])
        if max(lag + 2, history) <= k < steps and k % every == 0:  # the rollouts need the crowd as it is now
            forecasts.append((k, *_rollouts(crowd, people, dt)))
        sim.step((0.0, 0.0), render=False)
    xy_hist, vel_hist = np.stack(xy_hist), np.stack(vel_hist)
    radius = sim.agents()["radius"]
    fields = goal_fields(static_map, 40, np.random.default_rng(seed))
    learnt = None if prior is None or not len(prior["places"]) else place_fields(static_map, prior["places"])
    last = None if learnt is None else prior["transitions"].last_place(xy_hist, vel_hist, dt)
    errors: dict[str, list] = {}
    for k, f_interactions, f_intent, f_relaxed in forecasts:
        xy, vel = xy_hist[k], vel_hist[k]
        w = np.hypot(vel[:, 0], vel[:, 1]) > WALKING
        if not w.any():
            continue
        # turn rate: heading change between the velocities over the last 0.2 s, now and 0.5 s ago
        v_now = (xy_hist[k] - xy_hist[k - 2]) / (2 * dt)
        v_then = (xy_hist[k - lag] - xy_hist[k - lag - 2]) / (2 * dt)
        dh = (np.arctan2(v_now[:, 1], v_now[:, 0]) - np.arctan2(v_then[:, 1], v_then[:, 0]) + np.pi) % (2 * np.pi)
        rate = np.where(np.hypot(v_then[:, 0], v_then[:, 1]) > WALKING, (dh - np.pi) / (lag * dt), 0.0)
        past = slice(k - history + 1, k + 1)
        forecast = {"constant velocity": constant_velocity(xy[w], vel[w], dt),
                    "constant turn": constant_turn(xy[w], vel[w], rate[w], dt),
                    "off the walls": off_the_walls(xy[w], vel[w], radius[w], static_map, dt),
                    "interactions": f_interactions[:, w], "intent": f_intent[:, w],
                    "intent from the present velocity": f_relaxed[:, w],
                    "inferred goals": inferred_goals(fields, static_map, xy_hist[past, w], vel_hist[past, w], dt)}
        if prior is not None:
            forecast["building flows"] = prior["flows"].forecast(xy[w], vel[w], dt, N_STEPS)
            if learnt is not None:
                hist = (static_map, xy_hist[past, w], vel_hist[past, w], dt)
                share = np.log(np.maximum(prior["share"], 1e-6))[:, None]
                forecast["inferred places"] = inferred_places(learnt, share, *hist)
                forecast["learnt destinations"] = inferred_places(
                    learnt, prior["destinations"].log_prob(xy[w], vel[w]), *hist, follow_weight=0.3)
                forecast["learnt routines"] = inferred_places(learnt, prior["transitions"].log_prob(last[k, w]), *hist)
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
    ap.add_argument("--crowd-behaviour", nargs="+", choices=BEHAVIOURS, default=list(BEHAVIOURS),
                    help="the crowds to forecast (random: goals at random per session; intent: the building's "
                         "routines); several print side by side")
    ap.add_argument("--past-sessions", type=int, default=3,
                    help="sessions of each building (of --seconds each, other than the one scored) that the learnt "
                         "forecasts learn from; 0: none (no learnt rows)")
    args = ap.parse_args()
    if args.nav:
        os.environ[NAV_VARIABLE] = args.forecast
        Navigator.future_without_robot = _nav_future  # for episodes run in this process (one worker)
        cfg = NavConfig(replan_period=0.2, latency=0.1)
        rows = {args.forecast: summarise(run_many("gtblindsogm", episode_plan(args.episodes, args.seed), cfg,
                                                  args.nav / args.forecast, workers=args.workers))}
        print(table(rows))
        return
    behaviours = {b: pooled_errors(args, b) for b in args.crowd_behaviour}
    for behaviour, pooled in behaviours.items():
        print_table(behaviour, pooled, args.episodes)
    if len(behaviours) > 1:
        print_side_by_side(behaviours, np.random.default_rng(0))


def pooled_errors(args, behaviour: str) -> dict[str, dict]:
    """{forecast: {world seed: (N_STEPS, walkers)}} over the episodes' worlds, with this crowd behaviour (a learnt
    forecast is missing from the worlds whose past sessions gave it nothing to learn)."""
    pooled: dict[str, dict] = {}
    for seed, crowd in tqdm(episode_plan(args.episodes, args.seed), desc=f"worlds ({behaviour})", unit="world"):
        prior = building_prior(seed, crowd, behaviour, args.seconds, tuple(range(2, 2 + args.past_sessions))) \
            if args.past_sessions else None
        errors = episode_errors(seed, crowd, args.seconds, behaviour, prior)
        for name, e in errors.items():
            pooled.setdefault(name, {})[seed] = e
        cv = errors["constant velocity"]
        tqdm.write(f"world {seed} {crowd} ({behaviour}): {cv.shape[1]} walker samples, constant velocity off by "
                   f"{cv[10].mean():.2f} m at 1 s")
    return pooled


def print_table(behaviour: str, pooled: dict[str, dict], episodes: int) -> None:
    idx = [int(round(h / 0.1)) for h in HORIZONS]
    cv = np.concatenate(list(pooled["constant velocity"].values()), 1)
    print(f"\n{behaviour} crowds: {cv.shape[1]} walker samples over {episodes} worlds; mean (median) error in m, "
          "and the mean against constant velocity's")
    print("| forecast | " + " | ".join(f"{h:g} s" for h in HORIZONS) + " | "
          + " | ".join(f"/ CV at {h:g} s" for h in HORIZONS) + " |")
    print("|---|" + "---|" * (2 * len(HORIZONS)))
    for name, es in pooled.items():
        e = np.concatenate(list(es.values()), 1)
        cv_same = np.concatenate([pooled["constant velocity"][seed] for seed in es], 1)  # on the same worlds
        cells = [f"{e[i].mean():.3f} ({np.median(e[i]):.3f})" for i in idx]
        ratios = [f"{e[i].mean() / cv_same[i].mean():.2f}x" for i in idx]
        print(f"| {name} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")


def ratio_interval(errors: dict, cv: dict, step: int, rng, n: int = 1000) -> tuple[float, float, float]:
    """Mean error / constant velocity's at `step`, with a 95 % interval from resampling whole worlds, paired by
    world seed (over the worlds the forecast has)."""
    seeds = sorted(errors)
    e = np.array([[errors[s][step].sum(), errors[s].shape[1]] for s in seeds])
    c = np.array([cv[s][step].sum() for s in seeds])
    pick = rng.integers(0, len(e), (n, len(e)))
    boot = e[pick, 0].sum(1) / c[pick].sum(1)
    return e[:, 0].sum() / c.sum(), *np.percentile(boot, [2.5, 97.5])


def print_side_by_side(behaviours: dict[str, dict], rng) -> None:
    """The forecasts' error against constant velocity's, at 1, 2 and 4 s, one behaviour beside the other."""
    steps = (10, 20, 40)
    names = list(dict.fromkeys(n for pooled in behaviours.values() for n in pooled if n != "constant velocity"))
    print("\nmean error / constant velocity's (95 % interval, resampling worlds)")
    print("| forecast | " + " | ".join(f"{b}: {s / 10:g} s" for b in behaviours for s in steps) + " |")
    print("|---|" + "---|" * (len(steps) * len(behaviours)))
    cv_cells = []
    for b, pooled in behaviours.items():
        cv = np.concatenate(list(pooled["constant velocity"].values()), 1)
        cv_cells += [f"{cv[s].mean():.3f} m" for s in steps]
    print("| constant velocity (its error) | " + " | ".join(cv_cells) + " |")
    for name in names:
        cells = []
        for pooled in behaviours.values():
            for s in steps:
                if name not in pooled:  # a learnt forecast this behaviour's worlds gave nothing to learn
                    cells.append("-")
                    continue
                r, lo, hi = ratio_interval(pooled[name], pooled["constant velocity"], s, rng)
                cells.append(f"{r:.2f}x ({lo:.2f}-{hi:.2f})")
        print(f"| {name} | " + " | ".join(cells) + " |")

if __name__ == "__main__":
    main()
