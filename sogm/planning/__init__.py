"""Planners that read spatiotemporal costmaps (spatiotemporal.py), a static 2D A* baseline (astar.py),
and closed-loop navigation among simulated crowds (nav.py)."""

from sogm.planning.astar import GridPath, astar_2d, cost_to_go
from sogm.planning.spatiotemporal import PlannerConfig, SpatiotemporalPlanner, TimedPath, move_set

__all__ = ["GridPath", "PlannerConfig", "SpatiotemporalPlanner", "TimedPath", "astar_2d", "cost_to_go", "move_set"]
