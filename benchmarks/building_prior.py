"""What a forecaster can learn about a building from its past sessions' tracks (for benchmarks/forecast_floor.py).

    FlowPrior       the building's typical flows: per 0.5 m cell and 8 heading bins, the mean velocity 0.5 s later of
                    the people who walked there in that direction (how they turn, slow down or stop there)
    learnt_places   where people stood still for a while (>= 1 s), clustered: the building's places of interest as
                    its past sessions show them, with how often each was visited
    Destinations    per 1.5 m cell and heading bin, which learnt place the people walking there stopped at next
    Transitions     which learnt place people went to after which

All four are fitted on tracks (t, xy, vel) of sessions other than the one forecast: here the simulator's true tracks,
as a perfect tracker would log them.
"""

from __future__ import annotations

import numpy as np

WALKING = 0.3  # m/s
BINS = 8  # heading bins of 45 deg


def _heading_bin(vel: np.ndarray) -> np.ndarray:
    return (np.floor((np.arctan2(vel[..., 1], vel[..., 0]) + np.pi) / (2 * np.pi) * BINS).astype(int)) % BINS


class FlowPrior:
    """Mean future velocity by (cell, heading bin), fitted on tracks; `forecast` rolls people along it."""

    def __init__(self, bounds, cell: float = 0.5, lead: float = 0.5, dt: float = 0.1):
        x0, y0, x1, y1 = bounds
        self.origin, self.cell = np.array([x0, y0], float), cell
        self.shape = (int(np.ceil((y1 - y0) / cell)) + 1, int(np.ceil((x1 - x0) / cell)) + 1)
        self.lead = int(round(lead / dt))
        self.sum = np.zeros((*self.shape, BINS, 2))
        self.count = np.zeros((*self.shape, BINS))

    def _index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy - self.origin) / self.cell).astype(int)
        return np.clip(ij[..., 1], 0, self.shape[0] - 1), np.clip(ij[..., 0], 0, self.shape[1] - 1)

    def fit(self, xy: np.ndarray, vel: np.ndarray) -> "FlowPrior":
        """Add one session's tracks: xy, vel (T, A, 2) at the forecast's step. What is learnt is the change of
        velocity over the next `lead` s: nothing learnt is constant velocity."""
        now, later = slice(0, len(xy) - self.lead), slice(self.lead, len(xy))
        walking = np.hypot(vel[now, :, 0], vel[now, :, 1]) > WALKING
        r, c = self._index(xy[now][walking])
        b = _heading_bin(vel[now][walking])
        np.add.at(self.sum, (r, c, b), vel[later][walking] - vel[now][walking])
        np.add.at(self.count, (r, c, b), 1.0)
        return self

    def forecast(self, xy: np.ndarray, vel: np.ndarray, dt: float, n_steps: int, trust: float = 3.0) -> np.ndarray:
        """(n_steps, N, 2): each person's velocity changes as the people who walked their cell in their direction
        did (weighted n / (n + trust) by the prior's samples there); constant velocity where it has none."""
        p, v, out = xy.copy(), vel.copy(), [xy.copy()]
        for _ in range(n_steps - 1):
            r, c = self._index(p)
            b = _heading_bin(v)
            n = self.count[r, c, b]
            change = self.sum[r, c, b] / np.maximum(n, 1.0)[:, None]
            w = (n / (n + trust) * (np.hypot(v[:, 0], v[:, 1]) > 0.05))[:, None]
            v = v + w * change / self.lead
            p = p + v * dt
            out.append(p.copy())
        return np.stack(out)


def learnt_places(xy: np.ndarray, vel: np.ndarray, dt: float, radius: float = 1.5, stand: float = 1.0,
                  most: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Places (M, 2) where people stood (< 0.15 m/s) for at least `stand` s in tracks xy, vel (T, A, 2), greedily
    clustered within `radius`, the most visited first, and each one's share of the visits (M,)."""
    pts = xy[_stops(vel, int(round(stand / dt)))]  # each person counted once per stop
    centres, counts = [], []
    left = pts
    while len(left) and len(centres) < most:
        d = np.hypot(*(left[:, None] - left[None]).transpose(2, 0, 1))
        near = d < radius
        best = int(np.argmax(near.sum(1)))
        members = near[best]
        centres.append(left[members].mean(0))
        counts.append(int(members.sum()))
        left = left[~members]
    counts = np.asarray(counts, float)
    return np.asarray(centres).reshape(-1, 2), counts / max(counts.sum(), 1.0)


def _stops(vel: np.ndarray, k: int) -> np.ndarray:
    """(T, A) bool: a stop of at least k steps (< 0.15 m/s) starts k - 1 steps before."""
    slow = np.hypot(vel[..., 0], vel[..., 1]) < 0.15
    run = np.stack([slow[i:len(slow) - k + i + 1] for i in range(k)]).all(0)  # (T - k + 1, A)
    start = run & ~np.vstack([np.zeros((1, run.shape[1]), bool), run[:-1]])
    out = np.zeros(slow.shape, bool)
    out[k - 1:] = start
    return out


class Destinations:
    """Where people walking through a cell in a heading go next: counts (cells, bins, places) of the next learnt
    place (learnt_places) each walking person stopped at next, over past sessions."""

    def __init__(self, flows: FlowPrior, places: np.ndarray, share: np.ndarray, radius: float = 2.0):
        self.flows, self.places, self.share, self.radius = flows, places, share, radius
        self.count = np.zeros((*flows.shape, BINS, len(places)))

    def fit(self, xy: np.ndarray, vel: np.ndarray, dt: float, stand: float = 1.0) -> "Destinations":
        stop = _stops(vel, int(round(stand / dt)))
        T, A = stop.shape
        for a in range(A):
            when = np.flatnonzero(stop[:, a])
            if not len(when):
                continue
            d = np.hypot(*(xy[when, a][:, None] - self.places[None]).transpose(2, 0, 1))
            place = np.where(d.min(1) < self.radius, np.argmin(d, 1), -1)
            nxt = np.searchsorted(when, np.arange(T))  # the next stop at or after each time
            ok = nxt < len(when)
            dest = np.full(T, -1)
            dest[ok] = place[nxt[ok]]
            walking = (np.hypot(vel[:, a, 0], vel[:, a, 1]) > WALKING) & (dest >= 0)
            r, c = self.flows._index(xy[walking, a])
            np.add.at(self.count, (r, c, _heading_bin(vel[walking, a]), dest[walking]), 1.0)
        return self

    def log_prob(self, xy: np.ndarray, vel: np.ndarray, prior: float = 1.0) -> np.ndarray:
        """(M, N) log P(next place | cell, heading bin), the places' visit shares as a prior of `prior` samples."""
        r, c = self.flows._index(xy)
        n = self.count[r, c, _heading_bin(vel)] + prior * self.share[None]
        return np.log(n / n.sum(1, keepdims=True)).T


class Transitions:
    """Which learnt place people go to after which: counts (M, M) of consecutive stops at learnt places of the same
    person in past sessions; and, for the session forecast, each person's last stop so far."""

    def __init__(self, places: np.ndarray, share: np.ndarray, radius: float = 2.0):
        self.places, self.share, self.radius = places, share, radius
        self.count = np.zeros((len(places), len(places)))

    def _place_of(self, xy: np.ndarray) -> np.ndarray:
        d = np.hypot(*(xy[:, None] - self.places[None]).transpose(2, 0, 1))
        return np.where(d.min(1) < self.radius, np.argmin(d, 1), -1)

    def fit(self, xy: np.ndarray, vel: np.ndarray, dt: float, stand: float = 1.0) -> "Transitions":
        stop = _stops(vel, int(round(stand / dt)))
        for a in range(stop.shape[1]):
            seq = self._place_of(xy[stop[:, a], a])
            seq = seq[seq >= 0]
            if len(seq) < 2:
                continue
            seq = seq[np.r_[True, seq[1:] != seq[:-1]]]
            np.add.at(self.count, (seq[:-1], seq[1:]), 1.0)
        return self

    def last_place(self, xy: np.ndarray, vel: np.ndarray, dt: float, stand: float = 1.0) -> np.ndarray:
        """(T, A) the learnt place of each person's last stop up to each time (-1: none seen yet), causal."""
        stop = _stops(vel, int(round(stand / dt)))
        out = np.full(stop.shape, -1)
        for a in range(stop.shape[1]):
            when = np.flatnonzero(stop[:, a])
            if len(when):
                place = self._place_of(xy[when, a])
                idx = np.searchsorted(when, np.arange(len(stop)), side="right") - 1
                out[idx >= 0, a] = place[idx[idx >= 0]]
        return out

    def log_prob(self, last: np.ndarray, prior: float = 1.0) -> np.ndarray:
        """(M, N) log P(next place | last place); the visit shares where the last place is unknown."""
        rows = np.where(last[:, None] >= 0, self.count[np.maximum(last, 0)], 0.0) + prior * self.share[None]
        rows[np.arange(len(last)), np.maximum(last, 0)] *= np.where(last >= 0, 1e-3, 1.0)  # not where they were
        return np.log(rows / rows.sum(1, keepdims=True)).T
