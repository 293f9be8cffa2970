"""Pedestrians: ORCA (pyrvo) for local avoidance, geodesic distance fields for wayfinding.

People walk between points of interest at their own preferred speed (0.5-1.6 m/s), some in groups
that walk side by side, and some stand still for a while (at a goal, or chatting for long periods).
The robot is one more ORCA agent, so people react to it as to anyone else, except the inattentive ones
(looking at a phone, talking): they avoid other people and walls but not the robot, which must keep clear of
them itself. Without them a robot that drives straight at people is never hit, since ORCA people step aside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyrvo

from sogm.core.errors import SogmError
from sogm.simulator.body import people_mesh
from sogm.simulator.intent import Intent
from sogm.simulator.navgrid import NavGrid
from sogm.simulator.places import Routines

CROWDS = {"NONE": 0.0, "LOW": 2.0, "MEDIUM": 5.0, "HIGH": 10.0}  # people per 100 m^2 of free floor
# random: goals drawn at random in each session's free space; intent: the building's routines (sogm.simulator.intent)
BEHAVIOURS = ("random", "intent")
MAX_SPEED = 1.6
_DIRS = np.stack([np.cos(np.linspace(0, 2 * np.pi, 32, endpoint=False)),
                  np.sin(np.linspace(0, 2 * np.pi, 32, endpoint=False))], -1)


def _xy(v) -> tuple[float, float]:
    return (v.x, v.y)


def check_behaviour(name: str) -> str:
    if name not in BEHAVIOURS:
        raise SogmError(f"unknown crowd behaviour {name!r} (choose from {', '.join(BEHAVIOURS)})")
    return name


def crowd_density(name: str) -> float:
    key = str(name).upper()
    if key not in CROWDS:
        raise SogmError(f"unknown crowd level {name!r} (choose from {', '.join(CROWDS)})")
    return CROWDS[key]


@dataclass
class CrowdState:
    """Everything that changes per step, (A, ...) arrays."""

    xy: np.ndarray
    vel: np.ndarray
    heading: np.ndarray
    phase: np.ndarray
    swing: np.ndarray


class Crowd:
    """A seeded crowd in one session's world. `step(dt, robot_xy, robot_vel)` advances it."""

    def __init__(self, world, n: int, rng: np.random.Generator, dt: float, robot_xy: np.ndarray,
                 robot_radius: float, n_poi: int = 24, focus: np.ndarray | None = None, inattentive: float = 0.0,
                 routines: Routines | None = None):
        """focus (M, 2): where the robot will be (its route); part of the crowd starts and walks near it.
        inattentive: the fraction of people who do not avoid the robot. routines: the building's (sogm.simulator.
        places), for a crowd with intent; None walks between random points of interest (the random-goal crowd)."""
        if not 0.0 <= inattentive <= 1.0:
            raise SogmError(f"inattentive must be a fraction in [0, 1], got {inattentive}")
        self.world, self.rng, self.dt, self.n = world, rng, dt, n
        self.nav = NavGrid(world, inflate=0.3, resolution=0.2)
        focus = np.atleast_2d(robot_xy) if focus is None else focus
        n_near = n_poi // 2
        self.poi = np.concatenate([world.sample_free(rng, n_poi - n_near, inflate=0.5, min_sep=2.0),
                                   world.sample_free(rng, n_near, inflate=0.5, min_sep=2.0, near=focus, near_dist=4.0)])
        # geodesic distance to each POI, (K, H, W) on the 0.2 m grid, filled the first time a goal is used
        self._field_stack = np.zeros((len(self.poi), *self.nav.shape), np.float32)
        self._have = np.zeros(len(self.poi), bool)
        # persons
        self.height = rng.uniform(1.5, 1.9, n)
        self.width = np.clip(0.25 * self.height + rng.normal(0, 0.02, n), 0.36, 0.52)
        self.radius = 0.5 * self.width + 0.06
        slow = rng.random(n) < 0.1
        self.pref_speed = np.where(slow, rng.uniform(0.5, 0.8, n), np.clip(rng.normal(1.25, 0.18, n), 0.75, 1.55))
        self.reflectivity = rng.uniform(0.05, 0.6, n).astype(np.float32)
        # groups of 2-4 walk together: member 0 leads, the others keep a slot beside or behind
        self.group = np.arange(n)
        self.slot = np.zeros((n, 2))
        i = 0
        while i < n:
            size = int(rng.choice([1, 1, 1, 2, 2, 3, 4])) if n - i > 1 else 1
            size = min(size, n - i)
            for k in range(1, size):
                self.group[i + k] = i
                self.slot[i + k] = [(-0.7 if k == 3 else 0.0), 0.65 * (1 if k % 2 else -1) * (1 if k < 3 else 0)]
                self.pref_speed[i + k] = self.pref_speed[i]
            i += size
        self.leader = self.group == np.arange(n)
        # start positions: leaders anywhere free, followers next to their leader
        n_lead = int(self.leader.sum())
        n_focus = int(round(0.4 * n_lead))
        near_focus = world.sample_free(rng, n_focus, inflate=0.45, min_sep=1.2, avoid=np.atleast_2d(robot_xy),
                                       avoid_dist=2.5, near=focus, near_dist=6.0)
        # a cramped focus is a preference, not a failure: whoever does not fit near it starts anywhere free
        start = np.concatenate([near_focus, world.sample_free(rng, n_lead - len(near_focus), inflate=0.45, min_sep=1.2,
                                                              avoid=np.atleast_2d(robot_xy), avoid_dist=2.5)])
        if len(start) < self.leader.sum():
            raise SogmError(f"world too small for {n} people")
        xy = np.zeros((n, 2))
        xy[self.leader] = start
        heading = rng.uniform(-np.pi, np.pi, n)
        heading[~self.leader] = heading[self.group[~self.leader]]
        f = np.flatnonzero(~self.leader)
        xy[f] = self._slots(f, xy, heading)
        bad = world.clearance(xy) < self.radius + 0.05  # a follower's slot in a wall: anywhere free, off the robot
        xy[bad] = world.sample_free(rng, int(bad.sum()), inflate=0.45, min_sep=0.0, avoid=np.atleast_2d(robot_xy),
                                    avoid_dist=2.5).reshape(-1, 2)[: int(bad.sum())]
        self.goal = rng.integers(0, len(self.poi), n)
        self.goal[~self.leader] = self.goal[self.group[~self.leader]]
        # some people stand still for a while from the start (chatting, waiting), long or short
        self.wait_left = np.where(rng.random(n) < 0.25, rng.exponential(20.0, n), 0.0)
        self.wait_left[~self.leader] = self.wait_left[self.group[~self.leader]]
        # drawn only when asked for, so that crowds without inattentive people are what they always were
        self.inattentive = rng.random(n) < inattentive if inattentive > 0 else np.zeros(n, bool)
        self.best_remaining, self.stall = np.full(n, np.inf), np.zeros(n)  # headway towards the goal
        self.state = CrowdState(xy, np.zeros((n, 2)), heading, rng.uniform(0, 2 * np.pi, n), np.zeros(n))
        # drawn after everything above, so that both behaviours have the same people, starts and robot
        self.intent = Intent(self, routines) if routines is not None else None
        self._init_orca(robot_xy, robot_radius)

    # ---- set-up ---------------------------------------------------------------------------
    def _init_orca(self, robot_xy, robot_radius):
        obstacles = self._obstacle_polygons()
        self.sim = self._people_sim()
        self.robot_id = self.sim.add_agent((float(robot_xy[0]), float(robot_xy[1])))
        self.sim.set_agent_radius(self.robot_id, float(robot_radius + 0.15))
        self.sim.set_agent_max_speed(self.robot_id, 3.0)
        # the inattentive people's view: everyone but the robot, re-synced from self.sim before every step
        self.sim_blind = self._people_sim() if self.inattentive.any() else None
        for sim in (self.sim, self.sim_blind):
            if sim is not None:
                for poly in obstacles:
                    sim.add_obstacle(poly)
                sim.process_obstacles()

    def _people_sim(self):
        """An ORCA simulator holding the people (agent ids 0 .. n-1), without obstacles yet."""
        sim = pyrvo.RVOSimulator(self.dt, 3.0, 10, 2.0, 0.4, 0.3, MAX_SPEED)
        for a in range(self.n):
            sim.add_agent((float(self.state.xy[a, 0]), float(self.state.xy[a, 1])))
            sim.set_agent_radius(a, float(self.radius[a]))
            sim.set_agent_max_speed(a, float(min(MAX_SPEED, 1.2 * self.pref_speed[a])))
        return sim

    def _obstacle_polygons(self) -> list[list[tuple[float, float]]]:
        """The world's footprints as counter-clockwise ORCA polygons (boxes; circles as octagons around them)."""
        boxes, circles = self.world.footprints()
        polys = []
        for x, y, hx, hy, yaw in boxes:
            c, s = np.cos(yaw), np.sin(yaw)
            corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
            polys.append([(float(x + c * a - s * b), float(y + s * a + c * b)) for a, b in corners])
        for x, y, r in circles:
            a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
            rr = r / np.cos(np.pi / 8)
            polys.append([(float(x + rr * np.cos(t)), float(y + rr * np.sin(t))) for t in a])
        return polys

    def _fields_for(self, goals: np.ndarray) -> np.ndarray:
        """Geodesic distance fields (K, H, W) of all POIs; those of `goals` are computed on first use."""
        need = np.unique(goals[~self._have[goals]])
        if len(need):
            self._field_stack[need] = self.nav.distance_fields(self.poi[need])
            self._have[need] = True
        return self._field_stack

    def _slots(self, a: np.ndarray, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Where followers a (M,) should be: their slot in their leader's frame, (M, 2)."""
        lead = self.group[a]
        c, s = np.cos(heading[lead]), np.sin(heading[lead])
        sx, sy = self.slot[a, 0], self.slot[a, 1]
        return xy[lead] + np.stack([c * sx - s * sy, s * sx + c * sy], -1)

    # ---- stepping -------------------------------------------------------------------------
    def _wayfinding(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit direction (A, 2) down each agent's goal field, and the remaining distance (A,)."""
        fields = self._fields_for(self.goal)
        n = self.n
        probe = xy[:, None, :] + 0.6 * _DIRS[None]  # (A, 32, 2)
        r, c = self.nav.cell(probe.reshape(-1, 2))
        d = fields[np.repeat(self.goal, 32), r, c].reshape(n, 32).astype(float)
        r0, c0 = self.nav.cell(xy)
        rem = fields[self.goal, r0, c0].astype(float)
        best = np.argmin(d, 1)
        rows = np.arange(n)
        dl, d0, dr = d[rows, (best - 1) % 32], d[rows, best], d[rows, (best + 1) % 32]
        # refine between the best direction and its neighbours (parabola through three samples)
        with np.errstate(invalid="ignore"):
            den = dl - 2 * d0 + dr
            ok = np.isfinite(den) & (den > 1e-9)
        shift = np.zeros(n)
        shift[ok] = 0.5 * (dl[ok] - dr[ok]) / den[ok]
        ang = 2 * np.pi * (best + np.clip(shift, -0.5, 0.5)) / 32
        out = np.stack([np.cos(ang), np.sin(ang)], -1)
        to_goal = self.poi[self.goal] - xy
        direct = np.hypot(to_goal[:, 0], to_goal[:, 1])
        close = direct < 1.0
        out[close] = to_goal[close] / np.maximum(direct[close, None], 1e-6)
        rem = np.where(np.isfinite(rem), rem, direct)
        return out, rem

    def _random_goals(self, remaining: np.ndarray) -> None:
        """The random-goal crowd's arrivals and give-ups: a pause at the goal, then any point of interest 4 m off."""
        dt, rng = self.dt, self.rng
        lead = self.leader
        walking = self.wait_left <= 0
        arrived = lead & (remaining < 0.6) & walking
        # people who make no headway for 4 s (a jam in a doorway) give up and head somewhere else
        better = remaining < self.best_remaining - 0.3
        self.best_remaining = np.where(better, remaining, self.best_remaining)
        self.stall = np.where(better | ~walking, 0.0, self.stall + dt)
        gave_up = lead & walking & ~arrived & (self.stall > 4.0)
        for a in np.flatnonzero(arrived | gave_up):  # pause at the goal (sometimes long), then pick a new one
            if arrived[a]:
                self.wait_left[a] = rng.exponential(8.0) if rng.random() < 0.45 else 0.0
            choices = np.flatnonzero(np.hypot(*(self.poi - self.poi[self.goal[a]]).T) > 4.0)
            self.goal[a] = int(rng.choice(choices)) if len(choices) else int(rng.integers(len(self.poi)))
            self.best_remaining[a], self.stall[a] = np.inf, 0.0

    def step(self, robot_xy: np.ndarray, robot_vel: np.ndarray) -> CrowdState:
        """Advance by dt; returns the new state (the previous one is kept in self.prev)."""
        st, n, dt = self.state, self.n, self.dt
        direction, remaining = self._wayfinding(st.xy)
        hold = None
        if self.intent is None:
            self._random_goals(remaining)
        else:
            hold = self.intent.update(remaining)
            direction = direction * self.intent.pace(st.xy, remaining)[:, None]
        lead = self.leader
        members = ~lead
        self.goal[members] = self.goal[self.group[members]]
        self.wait_left[members] = self.wait_left[self.group[members]]
        waiting = self.wait_left > 0
        pref = direction * self.pref_speed[:, None]
        f = np.flatnonzero(members)
        if len(f):  # followers: walk to the group's goal, pulled towards their slot beside or behind the leader
            d = self._slots(f, st.xy, st.heading) - st.xy[f]
            near = np.hypot(d[:, 0], d[:, 1]) < 1.5  # farther (e.g. round a corner): just catch up on the route
            pf = pref[f] * np.where(near, 1.0, 1.15)[:, None] + 0.8 * d * near[:, None]
            sp = np.hypot(pf[:, 0], pf[:, 1])
            cap = self.pref_speed[f] * 1.15
            pref[f] = pf * np.minimum(1.0, cap / np.maximum(sp, 1e-9))[:, None]
        pref[waiting] = 0.0
        if hold is not None:  # waiting in line, the whole group
            pref[hold[self.group]] = 0.0
        for a in range(n):
            self.sim.set_agent_pref_velocity(a, (float(pref[a, 0]), float(pref[a, 1])))
        self.sim.set_agent_position(self.robot_id, (float(robot_xy[0]), float(robot_xy[1])))
        self.sim.set_agent_velocity(self.robot_id, (float(robot_vel[0]), float(robot_vel[1])))
        self.sim.set_agent_pref_velocity(self.robot_id, (float(robot_vel[0]), float(robot_vel[1])))
        if self.sim_blind is not None:  # the inattentive move as if the robot were not there
            for a in range(n):
                self.sim_blind.set_agent_position(a, _xy(self.sim.get_agent_position(a)))
                self.sim_blind.set_agent_velocity(a, _xy(self.sim.get_agent_velocity(a)))
                self.sim_blind.set_agent_pref_velocity(a, (float(pref[a, 0]), float(pref[a, 1])))
            self.sim_blind.do_step()
        self.sim.do_step()
        if self.sim_blind is not None:
            for a in np.flatnonzero(self.inattentive):
                self.sim.set_agent_position(a, _xy(self.sim_blind.get_agent_position(a)))
                self.sim.set_agent_velocity(a, _xy(self.sim_blind.get_agent_velocity(a)))
        xy = np.array([[p.x, p.y] for p in (self.sim.get_agent_position(a) for a in range(n))]).reshape(n, 2)
        vel = (xy - st.xy) / dt
        # never inside an obstacle: ORCA can be pushed through thin walls by a dense crowd
        inside = self.world.clearance(xy) < self.radius * 0.8
        if inside.any():
            xy[inside] = st.xy[inside]
            vel[inside] = 0.0
            for a in np.flatnonzero(inside):
                self.sim.set_agent_position(a, (float(xy[a, 0]), float(xy[a, 1])))
                self.sim.set_agent_velocity(a, (0.0, 0.0))
        speed = np.hypot(vel[:, 0], vel[:, 1])
        # heading turns towards the walking direction (people do not spin on the spot)
        target = np.where(speed > 0.15, np.arctan2(vel[:, 1], vel[:, 0]), st.heading)
        dh = (target - st.heading + np.pi) % (2 * np.pi) - np.pi
        heading = st.heading + np.clip(dh, -4.0 * dt, 4.0 * dt)
        # gait: one cycle per ~1.3 step lengths; swing grows with speed
        phase = st.phase + 2 * np.pi * speed * dt / (0.75 * self.height)
        swing = np.clip(0.45 * speed / 1.3, 0.0, 0.5)
        self.wait_left = np.maximum(self.wait_left - dt, 0.0)
        self.prev = st
        self.state = CrowdState(xy, vel, heading, phase, swing)
        return self.state

    def set_time_step(self, dt: float) -> None:
        """Step by dt from now on: both ORCA simulators, the inattentive people's included."""
        self.dt = dt
        for sim in (self.sim, self.sim_blind):
            if sim is not None:
                sim.set_time_step(dt)

    def snapshot(self) -> dict:
        """Everything a step changes (states, goals, waits, RNG, ORCA agents incl. the robot's)."""
        ids = range(self.sim.get_num_agents())
        orca = [((p.x, p.y), (v.x, v.y)) for p, v in
                ((self.sim.get_agent_position(a), self.sim.get_agent_velocity(a)) for a in ids)]
        return {"state": self.state, "prev": getattr(self, "prev", None), "wait_left": self.wait_left.copy(),
                "goal": self.goal.copy(), "rng": self.rng.bit_generator.state, "orca": orca, "dt": self.dt,
                "best_remaining": self.best_remaining.copy(), "stall": self.stall.copy(),
                "intent": None if self.intent is None else self.intent.snapshot()}

    def restore(self, snap: dict) -> None:
        """Return exactly to a snapshot: stepping on from here repeats what followed it."""
        self.state, self.prev = snap["state"], snap["prev"]
        self.wait_left, self.goal = snap["wait_left"].copy(), snap["goal"].copy()
        self.best_remaining, self.stall = snap["best_remaining"].copy(), snap["stall"].copy()
        self.rng.bit_generator.state = snap["rng"]
        if self.intent is not None:
            self.intent.restore(snap["intent"])
        self.set_time_step(snap["dt"])
        for a, (p, v) in enumerate(snap["orca"]):
            self.sim.set_agent_position(a, p)
            self.sim.set_agent_velocity(a, v)

    def interpolate(self, alpha: np.ndarray) -> CrowdState:
        """States at fractions alpha (S,) in [0, 1] of the last step: fields (S, A, ...); linear, heading on the
        circle."""
        a, b = self.prev, self.state
        w = np.asarray(alpha, float)[:, None]
        dh = (b.heading - a.heading + np.pi) % (2 * np.pi) - np.pi
        return CrowdState(a.xy[None] + w[..., None] * (b.xy - a.xy)[None],
                          np.broadcast_to(b.vel, (len(w), *b.vel.shape)),
                          a.heading[None] + w * dh[None], a.phase[None] + w * (b.phase - a.phase)[None],
                          a.swing[None] + w * (b.swing - a.swing)[None])

    def mesh(self, st: CrowdState, idx: np.ndarray | None = None):
        """People meshes (all, or those in idx): vertices, triangles, person per triangle, reflectivity per person."""
        keep = np.arange(self.n) if idx is None else np.asarray(idx)
        v, f, owner = people_mesh(st.xy[keep], st.heading[keep], st.phase[keep], st.swing[keep],
                                  self.height[keep], self.width[keep])
        return v, f, keep[owner], self.reflectivity
