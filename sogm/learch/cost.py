"""A learned cost: log C(f) = w . [f, tree features (f)] + sum_i eta_i tree_i(f), and its file, learned.json.

    C(state) = dt * exp(log C(f(state)))    seconds: with every weight 0, each state costs its time, dt

The file is plain JSON (json.load reads it; no pickle anywhere): the base feature names, the weights, every
regression tree as its node arrays (left and right child, split feature, threshold, leaf value; the layout of
scikit-learn's `tree_`), the planner and risk settings the cost was learned with, and how it was trained. Trees are
evaluated here with numpy, so loading a cost needs neither scikit-learn nor its version.

`state_cost(cost, sogm)` turns a learned cost into the per-state cost (K, H, W) of an SOGM for the planner, and
LearnedPlanner plans through it on the SOGM grid, with the navigator's call shape (`plan_sogm`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sogm.core.errors import SogmError
from sogm.core.io import write_json
from sogm.core.settings import apply_settings
from sogm.costmap.risk import RiskConfig, RiskMaps
from sogm.learch.features import StateSpace, check_features, state_space
from sogm.learch.planner import StateCostPlanner
from sogm.planning.spatiotemporal import PlannerConfig, TimedPath

FORMAT = "sogm-learned-cost"
VERSION = 1
LOG_COST_CLIP = 20.0  # |log C| is clipped here: exp stays finite and positive


@dataclass
class Tree:
    """A regression tree as node arrays; a leaf has left == -1. feature / threshold: go left when x <= threshold."""

    left: np.ndarray
    right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    value: np.ndarray
    estimator: object = field(default=None, repr=False, compare=False)  # the fitted one, while training (faster)

    @classmethod
    def from_sklearn(cls, estimator) -> "Tree":
        t = estimator.tree_
        return cls(t.children_left.astype(np.int64), t.children_right.astype(np.int64), t.feature.astype(np.int64),
                   t.threshold.astype(np.float64), t.value.reshape(-1).astype(np.float64), estimator)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(N,) values at the rows of x (N, F)."""
        if self.estimator is not None:
            return self.estimator.predict(np.asarray(x, np.float32))
        node = np.zeros(len(x), np.int64)
        for _ in range(len(self.left)):  # at most depth steps; the loop stops when every row is at a leaf
            inner = self.left[node] >= 0
            if not inner.any():
                break
            n = node[inner]
            go_left = x[np.flatnonzero(inner), self.feature[n]] <= self.threshold[n]
            node[inner] = np.where(go_left, self.left[n], self.right[n])
        return self.value[node]

    def to_json(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("left", "right", "feature", "threshold", "value")}

    @classmethod
    def from_json(cls, d: dict) -> "Tree":
        t = cls(*(np.asarray(d[k], dt) for k, dt in (("left", np.int64), ("right", np.int64),
                                                       ("feature", np.int64), ("threshold", np.float64),
                                                       ("value", np.float64))))
        n = len(t.left)
        if not n or any(len(a) != n for a in (t.right, t.feature, t.threshold, t.value)):
            raise ValueError("tree node arrays of unequal or zero length")
        if t.left.max() >= n or t.right.max() >= n:
            raise ValueError("tree child index out of range")
        return t


@dataclass
class LearnedCost:
    """log C = weights . [f, tree_features(f)] + sum(eta * tree(f)) over the base features `features`."""

    features: tuple[str, ...]
    weights: np.ndarray  # (F + len(tree_features),)
    tree_features: list = field(default_factory=list)  # Tree over the base features, used as extra features
    trees: list = field(default_factory=list)  # (eta, Tree) added to log C (hypothesis "trees")
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    risk: RiskConfig = field(default_factory=RiskConfig)
    settings: dict = field(default_factory=dict)  # how it was learned / what the feature space needs
    history: dict = field(default_factory=dict)

    @classmethod
    def zero(cls, features, planner: PlannerConfig | None = None, risk: RiskConfig | None = None,
             **kwargs) -> "LearnedCost":
        features = check_features(features)
        return cls(features, np.zeros(len(features)), planner=planner or PlannerConfig(), risk=risk or RiskConfig(),
                   **kwargs)

    @classmethod
    def linear(cls, weights: dict, features=None, **kwargs) -> "LearnedCost":
        """A log-linear cost from {feature: weight} (features default to the dict's keys, in order)."""
        names = tuple(features or weights)
        cost = cls.zero(names, **kwargs)
        cost.weights = np.array([float(weights.get(n, 0.0)) for n in names])
        return cost

    def expand(self, x: np.ndarray) -> np.ndarray:
        """(N, F) base features -> (N, F + m) with the m tree features appended."""
        if not self.tree_features:
            return x
        return np.concatenate([x] + [t.predict(x)[:, None].astype(x.dtype) for t in self.tree_features], 1)

    def log_cost(self, x: np.ndarray) -> np.ndarray:
        """log C at base features x (..., F)."""
        flat = np.asarray(x, np.float32).reshape(-1, x.shape[-1])
        out = self.expand(flat) @ self.weights.astype(np.float32)
        for eta, tree in self.trees:
            out = out + eta * tree.predict(flat)
        return np.clip(out, -LOG_COST_CLIP, LOG_COST_CLIP).reshape(x.shape[:-1])

    def state_cost(self, space: StateSpace, alternate: float = 1.0) -> np.ndarray:
        """(K, h, w) per-state cost (s) on a lattice: dt * C where visible, dt * alternate elsewhere."""
        dt = self.planner.dt
        cost = dt * np.exp(self.log_cost(space.features))
        return np.where(space.visible, cost, dt * alternate).astype(np.float32)

    def settings_for_space(self) -> dict:
        """The LearchConfig fields of the feature space this cost was learned on (visible_range, ...)."""
        keys = ("visible_range", "person_threshold", "distance_cap", "alternate_cost")
        return {k: self.settings[k] for k in keys if k in self.settings}

    def weight_dict(self) -> dict:
        names = list(self.features) + [f"tree_{i}" for i in range(len(self.tree_features))]
        return {n: float(w) for n, w in zip(names, self.weights)}

    # ---- the file ----------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "features": list(self.features),
                "weights": [float(w) for w in self.weights], "weight_names": list(self.weight_dict()),
                "tree_features": [t.to_json() for t in self.tree_features],
                "trees": [{"eta": float(e), "tree": t.to_json()} for e, t in self.trees],
                "planner": dataclasses.asdict(self.planner), "risk": dataclasses.asdict(self.risk),
                "settings": self.settings, "history": self.history}

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_json())

    @classmethod
    def from_json(cls, d: dict, where=None) -> "LearnedCost":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise SogmError(f"not a learned cost (want \"format\": \"{FORMAT}\")", where)
        if d.get("version") != VERSION:
            raise SogmError(f"learned cost version {d.get('version')} is not {VERSION}", where)
        try:
            features = check_features(d["features"])
            tree_features = [Tree.from_json(t) for t in d.get("tree_features", [])]
            trees = [(float(t["eta"]), Tree.from_json(t["tree"])) for t in d.get("trees", [])]
            weights = np.asarray(d["weights"], np.float64)
            planner = apply_settings(PlannerConfig(), d.get("planner", {}), where)
            risk = apply_settings(RiskConfig(), d.get("risk", {}), where)
        except KeyError as e:
            raise SogmError(f"corrupt learned cost: no field {e}", where) from None
        except (TypeError, ValueError) as e:
            raise SogmError(f"corrupt learned cost: {e}", where) from None
        except SogmError as e:
            raise SogmError(e.problem, where) from None
        if weights.shape != (len(features) + len(tree_features),):
            raise SogmError(f"{weights.shape[0] if weights.ndim else 0} weights for {len(features)} features and "
                            f"{len(tree_features)} tree features", where)
        if not np.isfinite(weights).all():
            bad = [n for n, w in zip(list(features) + [f"tree_{i}" for i in range(len(tree_features))], weights)
                   if not np.isfinite(w)]
            raise SogmError(f"weights not finite: {', '.join(bad)}", where)
        n = len(features)
        for t in tree_features + [t for _, t in trees]:
            if (t.feature[t.left >= 0] >= n).any():
                raise SogmError(f"a tree splits on feature index >= {n}", where)
            if not (np.isfinite(t.value).all() and np.isfinite(t.threshold[t.left >= 0]).all()):
                raise SogmError("a tree holds a value or threshold that is not finite", where)
        if not all(np.isfinite(eta) for eta, _ in trees):
            raise SogmError("a tree's eta is not finite", where)
        return cls(features, weights, tree_features, trees, planner, risk, d.get("settings", {}),
                   d.get("history", {}))

    @classmethod
    def load(cls, path: str | Path) -> "LearnedCost":
        path = Path(path)
        if not path.is_file():
            raise SogmError("no such learned cost file", path)
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise SogmError(f"not valid JSON: {e}", path) from None
        return cls.from_json(d, path)


def space_for(cost: LearnedCost, sogm: np.ndarray, dl: float = 0.12, valid: np.ndarray | None = None,
              half: int | None = None) -> StateSpace:
    """The StateSpace of an SOGM with the settings the cost was learned with (half: see state_space)."""
    s = cost.settings
    return state_space(sogm, cost.features, cost.planner, cost.risk, dl, valid, s.get("visible_range"),
                       s.get("person_threshold", 0.3), s.get("distance_cap", 2.0), half)


def state_cost(cost: LearnedCost, sogm: np.ndarray, dl: float = 0.12,
               half: int | None = None) -> tuple[np.ndarray, StateSpace]:
    """The learned cost of every state of one SOGM (T, 3, H, W): (K, h, w) seconds, positive, on the lattice
    (the SOGM grid cropped to the horizon's reach, StateSpace.half; or `half` cells each side of the centre, H // 2
    for the whole grid), and that StateSpace (blocked cells etc.)."""
    space = space_for(cost, sogm, dl, half=half)
    return cost.state_cost(space, cost.settings.get("alternate_cost", 1.0)), space


class LearnedPlanner(StateCostPlanner):
    """Plans through a learned cost with the Navigator's inputs (docs/learch.md, "In the navigator")."""

    def __init__(self, cost: LearnedCost, dl: float = 0.12):
        super().__init__(cost.planner, dl)
        self.cost = cost

    @classmethod
    def from_file(cls, path: str | Path, dl: float = 0.12) -> "LearnedPlanner":
        return cls(LearnedCost.load(path), dl)

    def plan_sogm(self, sogm: np.ndarray, maps: RiskMaps | None, terminal: np.ndarray,
                  blocked: np.ndarray | None = None, origin=None) -> TimedPath:
        """The plan from the centre of the SOGM grid: sogm (T, 3, H, W), terminal (H, W) m, blocked (H, W) bool
        (default: the learned cost's own, from the SOGM's static channel); origin: (x, y) of grid cell (0, 0)'s
        centre in the output frame (default: the robot at (0, 0)). maps is not read (the features compute their
        own risk maps with the cost's RiskConfig)."""
        costs, space = state_cost(self.cost, sogm, self.dl)
        b = space.blocked if blocked is None else space.crop(np.asarray(blocked, bool))
        path = self.plan_states(costs, space.crop(np.asarray(terminal, np.float32)), b)
        if origin is not None:
            h = sogm.shape[-1] // 2
            path.xy = path.xy + (np.asarray(origin, float) + h * self.dl)
            path.cells = path.cells + (h - space.half)
        return path
