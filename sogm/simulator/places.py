"""Places of interest of a building and its routines: where people go, how often, and what comes next.

The layout records its places while it builds the permanent structure (sogm.simulator.layouts): door openings,
desks in rooms, counter and shelf fronts, corridor ends, lifts at the hub's dead-end corridors and the middle of
halls. `routines(world)` gives each place a visit rate and the building a transition table (which place people
head for after each place), both seeded by the world seed alone: every session of a building keeps them, while
its furniture moves and its people change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sogm.core.errors import SogmError

# kind: (visit weight, shortest dwell s, mean extra dwell s, capacity: people served at once; 0 = no queue)
KINDS = {
    "door": (0.5, 0.0, 0.0, 0),
    "desk": (1.0, 3.0, 8.0, 2),
    "counter": (1.6, 2.0, 5.0, 1),
    "shelf": (1.0, 2.0, 4.0, 1),
    "corridor_end": (0.6, 0.0, 1.0, 0),
    "hall": (0.5, 0.0, 2.0, 0),
    "lift": (1.0, 4.0, 6.0, 4),
}
HOP = 3.0  # m: the next place is at least this far (nobody walks to the desk beside theirs)
REACH = 10.0  # m: the scale of how much nearer places are preferred
FAVOURITES = 2  # per place, the successors this building's people favour (its lanes)


@dataclass
class Routines:
    """A building's places (K,) and routines: xy (K, 2), kind names, visit rate (K,) summing to 1,
    transition (K, K) rows summing to 1 (zero diagonal), and each place's dwell and capacity."""

    xy: np.ndarray
    kind: list[str]
    rate: np.ndarray
    transition: np.ndarray
    dwell_min: np.ndarray
    dwell_mean: np.ndarray
    capacity: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def doors(self) -> np.ndarray:
        return self.xy[[k == "door" for k in self.kind]].reshape(-1, 2)

    def dwell(self, place: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """How long people stay at these places (s), drawn per visit."""
        place = np.asarray(place, int)
        return self.dwell_min[place] + rng.exponential(1.0, len(place)) * self.dwell_mean[place]

    def next_place(self, place: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The place each person heads for after `place` (K,), drawn from the building's transition table."""
        place = np.asarray(place, int)
        cum = np.cumsum(self.transition[place], 1)
        u = rng.random(len(place))[:, None] * cum[:, -1:]
        return np.minimum((u > cum).sum(1), len(self) - 1)

    def nearest(self, xy: np.ndarray) -> np.ndarray:
        """The place nearest each point (N, 2), straight line."""
        d = np.hypot(xy[:, None, 0] - self.xy[None, :, 0], xy[:, None, 1] - self.xy[None, :, 1])
        return np.argmin(d, 1)


def places_of(world) -> list[tuple[str, float, float]]:
    """The places (kind, x, y) the layout recorded for this permanent world."""
    places = world._cache.get("places")
    if not places:
        raise SogmError(f"world {world.seed} ({world.layout}) has no places of interest: crowds with intent need "
                        "a world built by sogm.simulator.layouts.permanent_world")
    return places


def routines(world, seed: int) -> Routines:
    """The routines of building `seed` (its permanent `world`): the same for every session of it."""
    places = places_of(world)
    kind = [k for k, _, _ in places]
    xy = np.array([(x, y) for _, x, y in places], float)
    params = np.array([KINDS[k] for k in kind], float)
    rng = np.random.default_rng([seed, 0x1A7E])
    # how popular each place is in this building, beyond its kind: some desks and counters draw more people
    rate = params[:, 0] * rng.lognormal(0.0, 0.5, len(kind))
    d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    w = rate[None] * np.exp(-d / REACH)
    far = d >= HOP
    w = np.where(far | ~far.any(1, keepdims=True), w, 0.0)
    np.fill_diagonal(w, 0.0)
    # each place's favourite successors carry most of its people: the lanes a building's crowd wears
    score = np.log(np.maximum(w, 1e-300)) + rng.gumbel(size=w.shape)
    fav = np.argsort(-score, 1)[:, :FAVOURITES]
    boost = np.ones_like(w)
    np.put_along_axis(boost, fav, 6.0, 1)
    w = w * boost
    if len(kind) == 1:
        w = np.ones((1, 1))
    transition = w / w.sum(1, keepdims=True)
    return Routines(xy, kind, rate / rate.sum(), transition, params[:, 1], params[:, 2], params[:, 3].astype(int))
