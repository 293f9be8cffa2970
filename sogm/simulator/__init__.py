"""A seeded lidar simulator with exact ground truth: worlds, crowds, a robot and a spinning lidar.

`simulate(out, sessions, frames, seed, preset, crowd)` records a multi-session log (sogm.data.log);
`Simulation(seed, preset, crowd, session_index)` steps one session interactively (closed loop).
Both use the same world, crowd, robot and lidar classes.

What a simulated session holds (beyond the log contract):
    meta.json           role "map" (session 0, few or no people) or "run"; sensor block (name, rings,
                        vfov_deg, elevations_deg, columns, rate_hz, min/max_range, height,
                        azimuth_step_deg, range_sigma); "simulator" (the arguments), layout, people
    frames/<stamp>.ply  x y z in the sensor frame *at each point's own time* (not deskewed), time in
                        [0, 0.1) s after the stamp (the sweep starts at the stamp, behind the sensor,
                        spinning clockwise), ring (vlp32: 0 = lowest; os0-64: 0 = top, as Ouster numbers
                        them; meta sensor.elevations_deg[ring] gives the angle), intensity 0..255
    gt/poses.txt        true T_world_sensor at each stamp (sweep start); small roll/pitch vibration
    gt/labels/*.npy     uint8 Label per point, index-aligned
    gt/instances/*.npy  int16 per point: the person (column of agents.npz) of a dynamic point, else -1
    gt/agents.npz       t (T,) stamps at 10 Hz running 4 s past the last frame, xy (T, A, 2), vel (T, A, 2),
                        present (T, A), heading (T, A), radius (A,) collision radius, height (A,)
    gt/world.json       static geometry of this session (World.load): things (walls, pillars, shelves,
                        ceiling, glass panes with "transmit", tables, chairs, boxes, carts, cabinets) with
                        label, reflectivity, parts (prisms) and 2D footprint,
                        free-floor rooms, bounds; World.clearance / occupancy for collision checks
    poses.txt           only with with_poses=True (a copy of gt/poses.txt)
Stamps start at 1.75e9 s + one day per session index (they look like a real recording's).
"""

from sogm.simulator.crowd import CROWDS
from sogm.simulator.layouts import LAYOUTS
from sogm.simulator.lidar import PRESETS, LidarPreset
from sogm.simulator.robot import ROBOT_RADIUS
from sogm.simulator.simulate import session_id, simulate
from sogm.simulator.simulation import Simulation
from sogm.simulator.world import World

__all__ = ["simulate", "Simulation", "World", "PRESETS", "LidarPreset", "CROWDS", "LAYOUTS", "ROBOT_RADIUS",
           "session_id"]
