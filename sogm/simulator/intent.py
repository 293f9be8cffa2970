"""Crowds with intent: people who follow the building's routines (sogm.simulator.places).

Most people walk from place to place of interest, choosing the next one from the building's transition table,
stay there a while (a dwell that depends on the place), and wait in line a short while when a place that serves
few at a time is taken (they stop short of it, one behind the other, and give up after their patience). Some are
wanderers (random points of the session, as the random-goal crowd walks), some stop now and then wherever they are
(a chat, a phone call). People slow down through doors and as they arrive. Groups (sogm.simulator.crowd) walk
together whatever their leader does. The routes are the crowd's own: down each place's distance field.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from sogm.simulator.places import Routines

ROUTINE, WANDERER, STOPPER = 0, 1, 2
ROLE_SHARES = (0.75, 0.15, 0.10)  # of the groups (leaders); followers do what their leader does
ARRIVE = 0.6  # m of path from a place: there
LINE_GAP = 0.75  # m between people waiting in line
LINE_FRONT = 1.2  # m of path from a taken place where the first in line stops
PLACE_CLEARANCE = 0.4  # m: a place (of this session) is at least this far from walls and furniture


def snap_places(nav, xy: np.ndarray) -> np.ndarray:
    """Places moved to the nearest free cell of this session's navigation grid with PLACE_CLEARANCE (furniture moves
    between sessions: a desk place under a table today moves beside it)."""
    ok = nav.free & (nav.clear >= PLACE_CLEARANCE)
    if not ok.any():
        ok = nav.free
    _, (ir, ic) = ndimage.distance_transform_edt(~ok, return_indices=True)
    r, c = nav.cell(xy)
    rr, cc = ir[r, c], ic[r, c]
    out = xy.copy()
    moved = (rr != r) | (cc != c)
    out[moved] = nav.origin + nav.resolution * np.stack([cc, rr], -1)[moved]
    return out


def _line_rank(goal: np.ndarray, remaining: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """For the people in mask: how many heading for the same place are nearer to it (their place in line)."""
    rank = np.zeros(len(goal), int)
    idx = np.flatnonzero(mask)
    if len(idx):
        order = idx[np.lexsort((remaining[idx], goal[idx]))]
        g = goal[order]
        start = np.r_[0, np.flatnonzero(np.diff(g)) + 1]
        first = np.repeat(start, np.diff(np.r_[start, len(g)]))
        rank[order] = np.arange(len(order)) - first
    return rank


class Intent:
    """The routines' state of one crowd. Goals index crowd.poi: the K places first, then the wanderers' points."""

    def __init__(self, crowd, routines: Routines):
        self.crowd, self.routines = crowd, routines
        rng, n, K = crowd.rng, crowd.n, len(routines)
        self.K = K
        self.n_points = len(crowd.poi)
        crowd.poi = np.concatenate([snap_places(crowd.nav, routines.xy), crowd.poi])
        crowd._field_stack = np.zeros((len(crowd.poi), *crowd.nav.shape), np.float32)
        crowd._have = np.zeros(len(crowd.poi), bool)
        lead, group = crowd.leader, crowd.group
        self.role = np.searchsorted(np.cumsum(ROLE_SHARES), rng.random(n) * sum(ROLE_SHARES), side="right")
        self.role = np.minimum(self.role, STOPPER)
        self.role[~lead] = self.role[group[~lead]]
        self.patience = rng.uniform(6.0, 15.0, n)  # s in line before trying another place
        goal = np.where(self.role == WANDERER, K + crowd.goal, routines.next_place(routines.nearest(crowd.state.xy),
                                                                                  rng))
        crowd.goal = np.where(lead, goal, goal[group])
        short = np.where(rng.random(n) < 0.1, rng.exponential(4.0, n), 0.0)
        crowd.wait_left = np.where(self.role == STOPPER, crowd.wait_left, short)
        crowd.wait_left[~lead] = crowd.wait_left[group[~lead]]
        self.at = np.full(n, -1)  # the place a group is staying at, -1 while walking
        self.queued = np.zeros(n)  # s waited in line for the current goal

    # ---- goals ----------------------------------------------------------------------------
    def _next_goals(self, people: np.ndarray, here: np.ndarray) -> None:
        """New goals for these leaders, who are at or gave up on place-or-point `here` (goal indices)."""
        c, K, rng = self.crowd, self.K, self.crowd.rng
        place = np.where(here < K, here, self.routines.nearest(c.poi[np.minimum(here, len(c.poi) - 1)]))
        nxt = self.routines.next_place(place, rng)
        wander = self.role[people] == WANDERER
        point = np.where(here >= K, here - K, 0)
        other = K + (point + 1 + rng.integers(0, max(self.n_points - 1, 1), len(people))) % self.n_points
        c.goal[people] = np.where(wander, other, nxt)
        c.best_remaining[people], c.stall[people], self.queued[people] = np.inf, 0.0, 0.0

    def _arrive(self, people: np.ndarray) -> None:
        c, K, rng = self.crowd, self.K, self.crowd.rng
        goal = c.goal[people]
        at_place = goal < K
        dwell = self.routines.dwell(np.minimum(goal, K - 1), rng)
        wander_wait = np.where(rng.random(len(people)) < 0.45, rng.exponential(8.0, len(people)), 0.0)
        role = self.role[people]
        dwell = np.where(role == WANDERER, wander_wait, dwell + (role == STOPPER) * rng.exponential(10.0, len(people)))
        c.wait_left[people] = np.where(at_place | (role == WANDERER), dwell, 0.0)
        self.at[people] = np.where(at_place & (dwell > 0), goal, -1)
        self._next_goals(people, goal)

    def update(self, remaining: np.ndarray) -> np.ndarray:
        """Arrivals, lines, give-ups and stops of this step; returns who waits in line (leaders, (A,) bool)."""
        c, K, dt, rng = self.crowd, self.K, self.crowd.dt, self.crowd.rng
        lead, walking = c.leader, c.wait_left <= 0
        self.at[walking] = -1  # a stay that ended frees its place
        goal = c.goal
        cap = np.where(goal < K, self.routines.capacity[np.minimum(goal, K - 1)], 0)
        taken = np.bincount(self.at[lead & (self.at >= 0)], minlength=K)
        full = (cap > 0) & (taken[np.minimum(goal, K - 1)] >= cap)
        coming = lead & walking & (cap > 0) & (remaining < 6.0)
        hold = coming & full & (remaining < LINE_FRONT + LINE_GAP * _line_rank(goal, remaining, coming))
        self.queued = np.where(hold, self.queued + dt, self.queued)
        better = remaining < c.best_remaining - 0.3
        c.best_remaining = np.where(better, remaining, c.best_remaining)
        c.stall = np.where(better | ~walking | hold, 0.0, c.stall + dt)
        arrived = lead & walking & ~hold & (remaining < ARRIVE)
        gave_up = lead & walking & ~arrived & ((c.stall > 4.0) | (self.queued > self.patience))
        hold &= ~gave_up
        if arrived.any():
            self._arrive(np.flatnonzero(arrived))
        if gave_up.any():
            people = np.flatnonzero(gave_up)
            self._next_goals(people, c.goal[people])
        # stoppers stop now and then wherever they are (about every 12 s of walking)
        stop = lead & walking & ~arrived & ~hold & (self.role == STOPPER) & (rng.random(c.n) < dt / 12.0)
        c.wait_left[stop] = rng.exponential(10.0, int(stop.sum()))
        return hold

    # ---- pace -----------------------------------------------------------------------------
    def pace(self, xy: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        """(A,) speed factor: slower through doors (down to 0.6 at a door's middle) and when arriving."""
        doors = self.routines.doors
        f = np.ones(len(xy))
        if len(doors):
            d = np.min(np.hypot(xy[:, None, 0] - doors[None, :, 0], xy[:, None, 1] - doors[None, :, 1]), 1)
            f = np.clip(0.6 + 0.4 * (d - 0.4), 0.6, 1.0)
        arriving = np.clip(0.4 + 0.4 * remaining, 0.4, 1.0) * (self.crowd.goal < self.K) + (self.crowd.goal >= self.K)
        return f * arriving

    # ---- snapshots ------------------------------------------------------------------------
    def snapshot(self) -> dict:
        return {"at": self.at.copy(), "queued": self.queued.copy()}

    def restore(self, snap: dict) -> None:
        self.at, self.queued = snap["at"].copy(), snap["queued"].copy()
