"""Features of the planner's states (x, y, t), from one SOGM: a registry of small feature functions.

A state is a cell of the planner's lattice at one of its planning steps: step k (k = 1 .. K) is reached k * dt
after the SOGM's stamp (PlannerConfig.dt, 0.3 s; K = horizon / dt = 13). Every feature function takes a
FeatureContext and returns either a (K, H, W) array (it changes with time) or an (H, W) one (it does not), on the
SOGM grid; `state_space` stacks them into (K, h, w, F) on the lattice (the grid cropped to what the horizon can
reach) with the visibility and the blocked cells. docs/learch.md describes each feature.

Time slices follow the planner's own convention (sogm.planning.spatiotemporal.step_risk): step k reads the SOGM
layers in ((k - 1) dt, k dt], so that `dynamic_risk` is exactly the dynamic term the hand-set planner charges.

To add a feature: decorate a function `f(ctx) -> (K, H, W) or (H, W)` with `@register("name")`; values should be
of order 1 (the learning rate assumes it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.ndimage import binary_dilation, distance_transform_edt

from sogm.core.errors import SogmError
from sogm.costmap.nav2 import disc_footprint
from sogm.costmap.risk import RiskConfig, RiskMaps, compute_risk
from sogm.planning.spatiotemporal import PlannerConfig, footprint_max, step_risk

PERMANENT, MOVABLE, DYNAMIC = 0, 1, 2
FEATURES: dict[str, Callable[["FeatureContext"], np.ndarray]] = {}
DEFAULT_FEATURES = ("constant", "static_risk", "dynamic_risk", "structure_distance", "person_distance",
                    "permanent", "movable", "dynamic")


def register(name: str):
    """Decorator: add a feature function to the registry under `name`."""
    def wrap(fn):
        FEATURES[name] = fn
        return fn
    return wrap


@dataclass
class FeatureContext:
    """One SOGM and what its features share: its risk maps, the planner's time steps, cached derived arrays."""

    sogm: np.ndarray  # (T, 3, H, W) float32 probabilities
    maps: RiskMaps
    planner: PlannerConfig
    dl: float = 0.12
    person_threshold: float = 0.3  # a dynamic probability at least this is a person (person_distance)
    distance_cap: float = 2.0  # m: distances are clipped here and divided by it
    cache: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return self.planner.n_steps

    def step_mean(self, layers: np.ndarray) -> np.ndarray:
        """(K, H, W) mean of the (T, H, W) layers in ((k - 1) dt, k dt] for step k = 1 .. K."""
        return step_risk(layers, self.planner)

    def step_max(self, layers: np.ndarray) -> np.ndarray:
        """(K, H, W) max of the layers in ((k - 1) dt, k dt]."""
        cfg = self.planner
        per = int(round(cfg.dt / cfg.map_dt))
        idx = np.minimum(np.arange(1, cfg.n_steps * per + 1), len(layers) - 1)
        return layers[idx].reshape(cfg.n_steps, per, *layers.shape[1:]).max(1)

    def capped_distance(self, occupied: np.ndarray) -> np.ndarray:
        """min(distance (m) from each cell centre to the nearest occupied cell, cap) / cap, per (..., H, W) layer;
        1 in a layer without an occupied cell."""
        occ = occupied.reshape(-1, *occupied.shape[-2:])
        out = np.ones(occ.shape, np.float32)
        for i, layer in enumerate(occ):
            if layer.any():
                d = distance_transform_edt(~layer) * self.dl
                out[i] = np.minimum(d, self.distance_cap) / self.distance_cap
        return out.reshape(occupied.shape)


@register("constant")
def _constant(ctx: FeatureContext) -> np.ndarray:
    """1 everywhere: the cost of a state's time, whatever is there."""
    return np.ones(ctx.sogm.shape[2:], np.float32)


@register("static_risk")
def _static_risk(ctx: FeatureContext) -> np.ndarray:
    """The static risk map (sogm.costmap.risk): walls and objects diffused, in [0, 1]."""
    return ctx.maps.static


@register("dynamic_risk")
def _dynamic_risk(ctx: FeatureContext) -> np.ndarray:
    """The dynamic risk of the step's layers, maximised over the robot's disc: the hand-set planner's term."""
    key = "dynamic_risk"
    if key not in ctx.cache:
        ctx.cache[key] = footprint_max(ctx.step_mean(ctx.maps.dynamic), ctx.planner.robot_radius, ctx.dl)
    return ctx.cache[key]


@register("structure_distance")
def _structure_distance(ctx: FeatureContext) -> np.ndarray:
    """min(distance to permanent structure (permanent probability >= 0.5 at t = 0), cap) / cap."""
    return ctx.capped_distance(ctx.sogm[0, PERMANENT] >= 0.5)


@register("person_distance")
def _person_distance(ctx: FeatureContext) -> np.ndarray:
    """min(distance to the nearest forecast person during the step, cap) / cap; 1 without anyone."""
    return ctx.capped_distance(ctx.step_max(ctx.sogm[:, DYNAMIC]) >= ctx.person_threshold)


@register("permanent")
def _permanent(ctx: FeatureContext) -> np.ndarray:
    """The forecast's permanent probability at the cell (t = 0)."""
    return ctx.sogm[0, PERMANENT]


@register("movable")
def _movable(ctx: FeatureContext) -> np.ndarray:
    """The forecast's movable probability at the cell (t = 0)."""
    return ctx.sogm[0, MOVABLE]


@register("dynamic")
def _dynamic(ctx: FeatureContext) -> np.ndarray:
    """The forecast's dynamic probability at the cell, the mean over the step's layers."""
    return ctx.step_mean(ctx.sogm[:, DYNAMIC])


def check_features(names) -> tuple[str, ...]:
    names = tuple(names)
    unknown = [n for n in names if n not in FEATURES]
    if unknown or not names:
        raise SogmError(f"unknown feature(s) {', '.join(unknown) or '(none given)'} (have: {', '.join(FEATURES)})")
    if len(set(names)) != len(names):
        raise SogmError(f"features named twice: {', '.join(names)}")
    return names


def lattice_half(planner: PlannerConfig, dl: float, size: int) -> int:
    """Cells from the lattice's centre to its edge: what the horizon can reach at v_max, at most the grid's."""
    return int(min(size // 2, np.ceil(planner.v_max * planner.horizon / dl) + 1))


@dataclass
class StateSpace:
    """The lattice of one timestep: features (K, h, w, F) float32, visible (K, h, w) bool, blocked (h, w) bool
    (the robot's disc would touch a lethal static cell), static (h, w) the static risk (for a terminal cost) and
    `half`: the lattice is the SOGM grid's cells [H//2 - half, H//2 + half] on both axes, its centre cell
    (half, half) the robot."""

    features: np.ndarray
    visible: np.ndarray
    blocked: np.ndarray
    half: int
    static: np.ndarray | None = None
    dl: float = 0.12

    def crop(self, full: np.ndarray) -> np.ndarray:
        """The lattice window of an (..., H, W) array of the SOGM grid."""
        c = full.shape[-1] // 2
        return full[..., c - self.half:c + self.half + 1, c - self.half:c + self.half + 1]


def state_space(sogm: np.ndarray, names, planner: PlannerConfig, risk: RiskConfig | None = None, dl: float = 0.12,
                valid: np.ndarray | None = None, visible_range: float | None = None, person_threshold: float = 0.3,
                distance_cap: float = 2.0, half: int | None = None) -> StateSpace:
    """Every feature of every state of one SOGM (T, 3, H, W) on the planner's lattice.

    valid (T,) bool: the SOGM layers that hold a forecast (a step reading an invalid layer is not visible).
    visible_range: m from the robot beyond which no state is visible (None: the whole grid, 8 m).
    half: the lattice's half-width in cells (default: what the horizon can reach; H // 2: the whole grid)."""
    risk = risk or RiskConfig()
    sogm = np.asarray(sogm, np.float32)
    ctx = FeatureContext(sogm, compute_risk(sogm, risk), planner, dl, person_threshold, distance_cap)
    k, (h, w) = planner.n_steps, sogm.shape[2:]
    half = lattice_half(planner, dl, min(h, w)) if half is None else min(int(half), min(h, w) // 2)
    space = StateSpace(np.empty(0), np.empty(0), np.empty(0), half, dl=dl)
    cols = []
    for name in check_features(names):
        f = np.asarray(FEATURES[name](ctx), np.float32)
        if f.shape not in ((k, h, w), (h, w)):
            raise SogmError(f"feature {name!r} returned shape {f.shape}, expected {(k, h, w)} or {(h, w)}")
        cols.append(np.broadcast_to(space.crop(f), (k, 2 * half + 1, 2 * half + 1)))
    space.features = np.ascontiguousarray(np.stack(cols, -1))
    lethal = ctx.maps.static_occ >= risk.lethal_probability
    space.blocked = space.crop(binary_dilation(lethal, structure=disc_footprint(planner.robot_radius, dl)))
    space.static = space.crop(ctx.maps.static)
    visible = np.ones((k, 2 * half + 1, 2 * half + 1), bool)
    if visible_range is not None:
        ax = (np.arange(2 * half + 1) - half) * dl
        visible &= (np.hypot(ax[:, None], ax[None, :]) <= visible_range)[None]
    if valid is not None:
        visible &= _steps_all_valid(np.asarray(valid, bool), planner)[:, None, None]
    space.visible = visible
    return space


def _steps_all_valid(valid: np.ndarray, planner: PlannerConfig) -> np.ndarray:
    """(K,) bool: every layer that step k reads is valid."""
    per = int(round(planner.dt / planner.map_dt))
    idx = np.minimum(np.arange(1, planner.n_steps * per + 1), len(valid) - 1)
    return valid[idx].reshape(planner.n_steps, per).all(1)
