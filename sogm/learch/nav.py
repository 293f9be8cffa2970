"""A learned cost in the navigator (`sogm nav --cost learned.json`): the NavConfig and the planner of a cost file.

sogm.navigation never imports this stage: the command builds the planner here and hands it to run_many /
run_episode, with NavConfig.cost naming the file (config.json records it, with the file's sha256).

The cost plans with the planner and risk settings it was learned with (its file's "planner" and "risk"): its
features are defined through them (the steps, the robot's disc, the risk maps), and the navigator drives at the
planner's v_max. Those replace the NavConfig's; a NavConfig whose planner or risk settings were changed from the
defaults to something else is refused rather than silently overridden.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sogm.core.errors import SogmError
from sogm.costmap.risk import RiskConfig
from sogm.learch.cost import LearnedCost, LearnedPlanner
from sogm.navigation.config import NavConfig
from sogm.planning.spatiotemporal import PlannerConfig


def with_learned_cost(cfg: NavConfig, path: str | Path | None = None) -> tuple[NavConfig, LearnedPlanner | None]:
    """(the NavConfig of episodes planned through the learned cost at `path` (default: cfg.cost), its planner);
    (cfg, None) without a cost. Bad files stop with a SogmError naming them."""
    path = path if path is not None else cfg.cost
    if path is None:
        return cfg, None
    path = Path(path).resolve()
    cost = LearnedCost.load(path)
    for name, default, learned in (("planner", PlannerConfig(), cost.planner), ("risk", RiskConfig(), cost.risk)):
        given = getattr(cfg, name)
        if given != default and given != learned:
            raise SogmError(f"the learned cost plans with the {name} settings it was learned with (its \"{name}\"); "
                            f"leave --set {name}.* at the defaults with --cost", path)
    cfg = dataclasses.replace(cfg, cost=str(path), planner=cost.planner, risk=cost.risk)
    return cfg, LearnedPlanner(cost)
