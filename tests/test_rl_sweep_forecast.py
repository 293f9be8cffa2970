"""A policy's forecast read from the lidar's sweeps (sogm.rl.sweep_forecast): the tracker's grids agree with the
linear grids the policy was trained on, a network's forecast lands in the policy's cells at the policy's horizons,
and `sogm nav --policy-forecast` runs a trained policy with them."""

from __future__ import annotations

import dataclasses
import json
import types

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from sogm.commands import run_command
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.navigation import predictors
from sogm.navigation.config import NavConfig
from sogm.navigation.simenv import NavSim
from sogm.rl import forecast
from sogm.rl.config import EnvConfig, ForecastConfig
from sogm.rl.sweep_forecast import SweepForecast
from sogm.rl.train import PPOConfig, train

LINEAR = ForecastConfig(source="linear")


def test_the_trackers_grids_agree_with_the_linear_grids_of_the_seen_people():
    env = NavSim(10002, "HIGH", "vlp32", goal_distance=9.0)
    sweeps = SweepForecast("tracker", LINEAR, env, NavConfig())
    centres = forecast.grid_centres(LINEAR)
    found, near = [], []
    for k in range(24):
        frame = env.sim.step((0.0, 0.0), render=True)
        sweeps.observe(frame, env.T_world_sensor, k, env.dt)
        grids = sweeps.grids(k, env.time, env.true_pose, env.dt)
        if k < 10 or k % 2:
            continue  # the tracker's velocities settle over the first second; it runs every replan (0.2 s)
        sw, crowd = env.sim.last_sweep, env.sim.crowd
        seen = np.unique(sw.instance[sw.labels == Label.DYNAMIC])
        linear = forecast.draw(centres, LINEAR, env.true_pose,
                               forecast.linear_futures(LINEAR, crowd.state.xy, crowd.state.vel, seen),
                               crowd.radius[seen]) > 0
        for h in range(3):  # each grid's cells within a cell of the other's
            found.append((linear[h] & binary_dilation(grids[h] > 0)).sum() / max(linear[h].sum(), 1))
            near.append(((grids[h] > 0) & binary_dilation(linear[h])).sum() / max((grids[h] > 0).sum(), 1))
    assert np.mean(found) > 0.85 and np.mean(near) > 0.75


class _OneCellAhead:
    """A run whose forecast has one cell on, 2.2 m ahead and 1.2 m left of the robot, from 1 s on."""

    config = types.SimpleNamespace(grid=GridConfig())

    @classmethod
    def from_run(cls, run):
        return cls()

    def predict_frames(self, frames, poses, tracks=None):
        g = self.config.grid
        out = np.zeros((g.n_steps, 3, g.size, g.size), np.float32)
        out[10:, 2, g.size // 2 + round(1.2 / g.dl), g.size // 2 + round(2.2 / g.dl)] = 0.8
        return out

    def for_risk(self, probs):
        return probs


def test_a_networks_forecast_lands_in_the_policys_cells_at_its_horizons(monkeypatch):
    monkeypatch.setattr(predictors, "Predictor", _OneCellAhead)
    env = NavSim(4, "LOW", "vlp32", goal_distance=9.0)
    nav = NavConfig(network_latency=None, replan_period=0.2)
    sweeps = SweepForecast("network", LINEAR, env, nav, run="run")
    last = max(sweeps.builder.frame_steps) + 1  # the first replan (every second step) with the run's window
    last += last % 2
    for k in range(last + 1):
        sweeps.observe(env.sim.step((0.0, 0.0), render=True), env.T_world_sensor, k, env.dt)
    grids = sweeps.grids(last, env.time, env.true_pose, env.dt)
    # (2.2, 1.2) m in the robot frame: column (2.2 + 4) // 0.5 = 12, row (1.2 + 4) // 0.5 = 10 of the 16 x 16
    for h in range(3):
        assert grids[h, 10, 12] == 1.0 and grids[h].sum() == 1.0
    assert sweeps.grids(last + 1, env.time, env.true_pose, env.dt) is grids  # held between replans
    with pytest.raises(SogmError, match="needs --run"):
        SweepForecast("network", LINEAR, env, nav)
    with pytest.raises(SogmError, match="reach past"):
        SweepForecast("tracker", ForecastConfig(source="linear", horizons=(5.0,)), env, nav)


def test_sogm_nav_runs_a_forecast_policy_with_the_trackers_grids(tmp_path):
    cfg = EnvConfig(seed=1000, episodes=2, cache=2, time_limit=1.0, forecast=LINEAR)
    policy = train(tmp_path / "run", cfg, 128, PPOConfig(envs=2, n_steps=64, batch_size=64, n_epochs=1,
                                                          net_arch=(16,)), progress=False)
    out = tmp_path / "nav"
    args = ["nav", "--policy", str(policy), "--episodes", "2", "--seed", "10000", "--crowd", "LOW", "--time-limit",
            "1", "--policy-forecast", "own", "tracker", "--out", str(out)]
    assert run_command(args + ["--workers", "2"]) == 0
    table = (out / "table.md").read_text()
    assert "| ppo-run | 2 |" in table and "| ppo-run+tracker | 2 |" in table
    recorded = json.loads((out / "ppo-run+tracker" / "config.json").read_text())
    assert recorded["forecast_from"]["source"] == "tracker" and "forecast_from" not in json.loads(
        (out / "ppo-run" / "config.json").read_text())
    assert run_command(args + ["--set", "crowd_behaviour=intent"]) == 2  # other settings: refused, not mixed in
    scan_only = train(tmp_path / "scan", dataclasses.replace(cfg, forecast=ForecastConfig()), 64,
                      PPOConfig(envs=1, n_steps=64, batch_size=64, n_epochs=1, net_arch=(16,)), progress=False)
    assert run_command(["nav", "--policy", str(scan_only), "--policy-forecast", "tracker", "--episodes", "1",
                        "--out", str(tmp_path / "none")]) == 2
