"""A policy's forecast observation from the lidar's sweeps, in the full simulator (`sogm nav --policy P.zip
--policy-forecast SOURCE`): one of sogm nav's own predictors in place of the grid the policy was trained on, so
that a policy trained in the fast environment is measured with what a robot would have.

    tracker   LinSOGM: the perceiver's tracks of the points off the map, moved on at constant velocity
    network   DeepSOGM: a trained run's forecast of its sweeps, running beside the policy with NavConfig's
              network latency, as it runs beside the planner

The fast environment's grids are 1 in the cells a person's disc will reach: here a cell is 1 where any SOGM cell in
it reaches the risk maps' lethal probability at the horizon's step. The robot knows the simulator's map and pose, as
the policy does in the full simulator.
"""

from __future__ import annotations

import numpy as np

from sogm.core.errors import SogmError
from sogm.navigation.config import NavConfig
from sogm.navigation.predictors import DeepSOGM, LinSOGM, Observation, Perceiver
from sogm.rl.config import ForecastConfig
from sogm.tracking.perception import cell_centres_world

SOURCES = ("tracker", "network")


class SweepForecast:
    """The forecast grids (H, G, G) of one episode: observe() each sweep, grids() before each action. The predictor
    runs every NavConfig.replan_period, as it does for the planner; between, the last grids hold."""

    def __init__(self, source: str, forecast: ForecastConfig, env, nav: NavConfig, run: str | None = None):
        if source not in SOURCES:
            raise SogmError(f"unknown policy forecast {source!r} (choose from {', '.join(SOURCES)})")
        m = env.true_map
        self.perceiver = Perceiver(m, nav.perception)
        if source == "network":
            if run is None:
                raise SogmError("--policy-forecast network needs --run RUN (a trained run directory)")
            self.builder = DeepSOGM(m, run, observed_present=nav.observed_present,
                                    network_latency=nav.network_latency)
        else:
            self.builder = LinSOGM(m)
        grid = self.builder.grid
        self.layers = np.rint(np.asarray(forecast.horizons) / grid.dt).astype(int)
        if self.layers.max() >= grid.n_steps:
            raise SogmError(f"the policy's horizons {forecast.horizons} s reach past the SOGM's "
                            f"{(grid.n_steps - 1) * grid.dt:.1f} s")
        self.every = max(1, int(round(nav.replan_period / env.dt)))
        self.lethal = nav.risk.lethal_probability
        self.shape = (len(forecast.horizons), forecast.cells, forecast.cells)
        # the policy cell (row along y, column along x, as sogm.rl.forecast.grid_centres) of every SOGM cell
        local = cell_centres_world(np.zeros(3), grid).reshape(-1, 2)
        half = 0.5 * forecast.cells * forecast.resolution
        col, row = (np.floor((local + half) / forecast.resolution).astype(int)).T
        self.inside = (col >= 0) & (col < forecast.cells) & (row >= 0) & (row < forecast.cells)
        self.cell = (row * forecast.cells + col)[self.inside]
        self.sweeps = {}  # step -> (Frame, T_world_sensor) the predictor may still read
        self.last_step = None
        self.current = np.zeros(self.shape, np.float32)

    def observe(self, frame, T_world_sensor: np.ndarray, step: int, dt: float) -> None:
        """The sweep of sim step `step` (its points in the sensor frame at T_world_sensor)."""
        gap = dt * (step - self.last_step) if self.last_step is not None else dt
        self.perceiver.update(frame.points, T_world_sensor, gap)
        self.last_step = step
        oldest = step - max(self.builder.frame_steps)
        self.sweeps = {k: v for k, v in self.sweeps.items() if k >= oldest}
        self.sweeps[step] = (frame, T_world_sensor)

    def grids(self, step: int, stamp: float, pose: np.ndarray, dt: float) -> np.ndarray:
        """(H, G, G) float32 {0, 1} at sim step `step` (time `stamp`, the robot at `pose`)."""
        if step % self.every:
            return self.current
        sweeps = [self.sweeps.get(step - s, (None, None)) for s in self.builder.frame_steps]
        obs = Observation(stamp, np.asarray(pose, float), [T for _, T in sweeps], dt, [f for f, _ in sweeps])
        dynamic = self.builder.predict(obs, self.perceiver)[self.layers, 2].reshape(len(self.layers), -1)
        out = np.zeros((len(self.layers), self.shape[1] * self.shape[2]), np.float32)
        hit = dynamic[:, self.inside] >= self.lethal
        for h in range(len(self.layers)):
            out[h, np.unique(self.cell[hit[h]])] = 1.0
        self.current = out.reshape(self.shape)
        return self.current

    @property
    def network_s(self) -> float:
        return getattr(self.builder, "network_s", 0.0)
