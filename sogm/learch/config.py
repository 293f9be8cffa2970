"""LearchConfig: every setting of dynamic LEARCH (docs/learch.md); `sogm learch train --set field=value` reaches
each, the nested planner and risk sections included."""

from __future__ import annotations

from dataclasses import dataclass, field

from sogm.core.errors import SogmError
from sogm.costmap.risk import RiskConfig
from sogm.learch.features import DEFAULT_FEATURES, check_features
from sogm.planning.spatiotemporal import PlannerConfig

HYPOTHESES = ("linear", "trees")


@dataclass(frozen=True)
class LearchConfig:
    features: tuple[str, ...] = DEFAULT_FEATURES
    iterations: int = 12
    # the exponentiated update log C += eta_i * R, eta_i = eta / (1 + i) ** eta_decay
    eta: float = 1.0
    eta_decay: float = 0.5
    # the projection of the functional gradient: "linear" (weighted least squares over the features, log C stays
    # log-linear) or "trees" (a regression tree per iteration, added to log C)
    hypothesis: str = "linear"
    ridge: float = 1e-3  # least squares: ridge weight, per unit of total sample weight
    tree_depth: int = 3  # the trees of hypothesis "trees" and the tree features
    tree_min_leaf: int = 20  # samples per leaf
    # regression trees used as new features of the linear cost (the paper's feature learning): one is fitted to
    # the functional gradient every `tree_every` iterations, until there are this many; its weight is learned
    tree_features: int = 0
    tree_every: int = 2
    balanced: bool = True  # equal total weight to the positive and the negative regression targets
    # replan the example within this many metres of the demonstration (None: the demonstration itself)
    corridor: float | None = None
    # loss augmentation: the plan that the gradient compares with is made on C * exp(-margin) at the states
    # farther than `tolerance` from the demonstration (0: none)
    margin: float = 0.5
    tolerance: float = 0.3  # m (the robot's radius): a plan state this close to the demonstrated one reproduces it
    # filtering: per demonstration, learn with an over-expressive hypothesis (trees of filter_depth), and drop the
    # timesteps whose slack is above median + filter_k * MAD (at most filter_max of them); None: no filtering
    filter_k: float | None = None
    filter_depth: int = 6
    filter_iterations: int = 8
    filter_max: float = 0.25
    # the cost of a state outside the visible region, in units of dt (the cost of a featureless state, log C = 0)
    alternate_cost: float = 1.0
    visible_range: float | None = None  # m from the robot; None: the whole SOGM grid (8 m)
    min_remaining: float = 0.6  # s of demonstration left for a timestep to be an example
    person_threshold: float = 0.3  # a dynamic probability at least this is a person (feature person_distance)
    distance_cap: float = 2.0  # m, the distance features' range
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    risk: RiskConfig = field(default_factory=RiskConfig)
    seed: int = 0

    def __post_init__(self):
        check_features(self.features)
        bad = []
        if self.hypothesis not in HYPOTHESES:
            bad.append(f"hypothesis must be one of {', '.join(HYPOTHESES)}, got {self.hypothesis!r}")
        if self.iterations < 0 or self.tree_features < 0 or self.tree_every < 1 or self.tree_depth < 1:
            bad.append("iterations, tree_features >= 0, tree_every, tree_depth >= 1")
        if not self.eta > 0 or self.margin < 0 or self.tolerance < 0 or self.ridge < 0:
            bad.append("eta > 0, margin, tolerance, ridge >= 0")
        if self.corridor is not None and self.corridor < 0:
            bad.append(f"corridor must be >= 0 m or null, got {self.corridor}")
        if self.filter_k is not None and (self.filter_k < 0 or not 0 < self.filter_max <= 1):
            bad.append("filter_k >= 0 and 0 < filter_max <= 1")
        if not self.alternate_cost > 0:
            bad.append(f"alternate_cost must be > 0 (costs are positive), got {self.alternate_cost}")
        if bad:
            raise SogmError("LearchConfig: " + "; ".join(bad))

    def feature_settings(self) -> dict:
        """What building a state space needs, beyond the planner and risk settings (stored with a cost)."""
        return {"visible_range": self.visible_range, "person_threshold": self.person_threshold,
                "distance_cap": self.distance_cap, "alternate_cost": self.alternate_cost}
