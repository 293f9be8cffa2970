"""Learned costs from demonstrations: dynamic LEARCH over the SOGM costmaps (docs/learch.md).

    features.py   per-state features (x, y, t) from an SOGM: a registry of small functions
    planner.py    the time-expanded planner with a per-state cost; terminal costs; a path's cost
    cost.py       the learned cost (log-linear, tree features, tree ensembles), learned.json, LearnedPlanner
    demos.py      demonstrations on disk (one npz each)
    experts.py    synthetic experts in the simulator, driven by a hidden cost
    sources.py    demonstrations from logs: simulated pedestrians, a robot's own trajectory
    train.py      dynamic LEARCH: examples, the functional gradient, its projection, filtering, evaluation
    nav.py        a cost file in the navigator (`sogm nav --cost`): its NavConfig and planner
    costmap.py    learned cost maps beside the hand-set ones (`sogm costmap --cost`)
"""

from sogm.learch.config import LearchConfig
from sogm.learch.cost import LearnedCost, LearnedPlanner, state_cost
from sogm.learch.demos import Demonstration, load_demo, load_demos
from sogm.learch.features import DEFAULT_FEATURES, FEATURES, register, state_space
from sogm.learch.train import evaluate, learn, prepare, train

__all__ = ["DEFAULT_FEATURES", "FEATURES", "Demonstration", "LearchConfig", "LearnedCost", "LearnedPlanner",
           "evaluate", "learn", "load_demo", "load_demos", "prepare", "register", "state_cost", "state_space",
           "train"]
