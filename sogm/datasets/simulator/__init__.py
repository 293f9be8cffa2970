"""A seeded lidar simulator with exact ground truth: worlds, crowds, a robot and a spinning lidar.

`simulate(out, ...)` records a multi-session log; `Simulation` steps one session interactively.
"""

from sogm.datasets.simulator.crowd import CROWDS
from sogm.datasets.simulator.lidar import PRESETS, LidarPreset
from sogm.datasets.simulator.robot import ROBOT_RADIUS
from sogm.datasets.simulator.simulate import session_id, simulate
from sogm.datasets.simulator.simulation import Simulation
from sogm.datasets.simulator.world import LAYOUTS, World

__all__ = ["simulate", "Simulation", "World", "PRESETS", "LidarPreset", "CROWDS", "LAYOUTS", "ROBOT_RADIUS",
           "session_id"]
